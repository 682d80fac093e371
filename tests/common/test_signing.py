"""common/signing.py: model statements, ed25519 keys on disk, and what a verifier refuses."""

from __future__ import annotations

import os
import stat

import pytest
from fixtures.signing import SIGNER, signed, trust

from common.messages import ModelAnnouncement, ModelInfo
from common.signing import ModelSigner, ModelTrust, SignatureError, check_blob, write_keypair

BLOB = b"weights" * 10
SHA = __import__("hashlib").sha256(BLOB).hexdigest()


def ann(**kw) -> ModelAnnouncement:
    base = dict(
        version="v0002",
        arch="lite",
        classes=["cans", "bowls"],
        sha256=SHA,
        size_bytes=len(BLOB),
        fetch_key="weaksight/models/registry/v0002",
    )
    return ModelAnnouncement(**{**base, **kw})


def test_a_signed_announcement_verifies_and_names_its_bytes() -> None:
    v = trust().verifier("weaksight")
    a = signed(ann())
    assert v.check_announcement(a, "") == SIGNER.public
    check_blob(BLOB, a)
    # the record of the same artifact carries the same statement, so the same signature verifies it
    rec = ModelInfo(version="v0002", arch="lite", classes=["cans", "bowls"], sha256=SHA, size_bytes=len(BLOB))
    assert v.check(rec, a.signature, a.signer) == SIGNER.public
    with pytest.raises(SignatureError, match="not the signed ones"):
        check_blob(BLOB + b"x", a)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"sha256": "0" * 64}, "does not match"),
        ({"classes": ["cans", "attacker"]}, "does not match"),
        ({"version": "v0003"}, "does not match"),
        ({"size_bytes": 1}, "does not match"),
    ],
)
def test_any_change_to_the_signed_fields_is_refused(change, match) -> None:
    tampered = signed(ann()).model_copy(update=change)
    with pytest.raises(SignatureError, match=match):
        trust().verifier("weaksight").check(tampered)


def test_unsigned_untrusted_and_outside_the_prefix_are_refused() -> None:
    v = trust().verifier("weaksight")
    with pytest.raises(SignatureError, match="not signed"):
        v.check_announcement(ann(), "")
    other = ModelSigner.generate()
    with pytest.raises(SignatureError, match="not trusted"):
        v.check(signed(ann(), other))
    for key in ("attacker/weights", "weaksight/models/registry/v1/x", "weaksight/models/registry/*", "x"):
        with pytest.raises(SignatureError, match="fetch_key"):
            v.check_announcement(signed(ann(fetch_key=key)), "")
    with pytest.raises(SignatureError, match="no trusted key"):
        ModelTrust().verifier("weaksight").check(signed(ann()))
    with pytest.raises(SignatureError, match="base64"):
        v.check(ann(signature="!!!", signer=SIGNER.public))


def test_allow_unsigned_is_explicit_and_still_checks_the_prefix() -> None:
    v = ModelTrust(allow_unsigned=True).verifier("weaksight")
    assert v.check_announcement(ann(), "") == ""
    with pytest.raises(SignatureError, match="fetch_key"):
        v.check_announcement(ann(fetch_key="attacker/weights"), "")


def test_key_files_and_trust_by_path(tmp_path) -> None:
    priv, pub = write_keypair(tmp_path / "keys" / "signing.key")
    assert stat.S_IMODE(os.stat(priv).st_mode) == 0o600 and pub.read_text().startswith("ed25519 ")
    with pytest.raises(SignatureError, match="already exists"):
        write_keypair(priv)
    signer = ModelSigner.load(priv)
    assert signer.public == pub.read_text().strip()
    assert ModelSigner.load_or_create(priv).public == signer.public
    # a path is read when first needed: a verifier made before the key exists trusts it afterwards
    later = tmp_path / "later.key"
    v = ModelTrust(trusted_keys=[str(later.with_suffix(".pub"))]).verifier("weaksight")
    with pytest.raises(SignatureError, match="no trusted key"):
        v.check(signed(ann()))
    new = ModelSigner.load_or_create(later)
    assert v.check(signed(ann(), new)) == new.public
    with pytest.raises(SignatureError, match="is not 'ed25519"):
        ModelTrust(trusted_keys=["ed25519 short"]).verifier("weaksight").check(signed(ann()))
    (tmp_path / "bad.key").write_text("not a key")
    with pytest.raises(SignatureError, match="cannot read"):
        ModelSigner.load(tmp_path / "bad.key")
