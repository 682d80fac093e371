"""Signed models: the trainer's registry signs every artifact with ed25519; recognizers and labelers load or
follow a model only when a trusted key signed it.

What is signed is a *statement* about the artifact, not the announcement: the format tag, version, sha256,
size, architecture and classes, as canonical JSON (`model_statement`). The registry stores the signature and
the signer's public key with the record (meta.json), announcements and the registry's chunk 0 carry them, and
a consumer checks (`ModelTrust.check`):

1. the weights key is under the deployment's registry prefix (``<prefix>/models/registry/<version>``), so an
   announcement cannot point at a queryable of its own elsewhere;
2. the signature verifies with one of the configured trusted public keys;
3. after the download, the bytes' sha256 is the signed one (the caller does this with `check_blob`).

Keys: the private key is a PKCS#8 PEM file (mode 0600), the public key a one-line text file
``ed25519 <base64 of the 32 raw bytes>`` (`write_keypair`, ``weaksight trainer keygen``). A trusted key in a
config is that base64 text or the path of such a file; a path is read when first needed, so a verifier may
start before the trainer has created its key on the same machine.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

STATEMENT_FORMAT = "weaksight-model-signature/1"
PUBLIC_TAG = "ed25519"
_B64_KEY = re.compile(r"^(?:ed25519\s+)?([A-Za-z0-9+/]{43}=)$")


class SignatureError(ValueError):
    """A model that must not be loaded: unsigned, signed by an unknown key, tampered, or from the wrong key."""


def model_statement(version: str, sha256: str, size_bytes: int, arch: str, classes: Sequence[str]) -> bytes:
    """The bytes a model signature covers (canonical JSON: sorted keys, no spaces)."""
    body = {
        "format": STATEMENT_FORMAT,
        "version": str(version),
        "sha256": str(sha256).lower(),
        "size_bytes": int(size_bytes),
        "arch": str(arch),
        "classes": [str(c) for c in classes],
    }
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def statement_of(obj: Any) -> bytes:
    """`model_statement` of anything with version/sha256/size_bytes/arch/classes (record, announcement)."""
    return model_statement(obj.version, obj.sha256, obj.size_bytes, obj.arch, obj.classes)


# --- keys ---------------------------------------------------------------------------------------------------


def _ed25519() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519


def public_text(public_key: Any) -> str:
    """``ed25519 <base64>`` of a public key object."""
    from cryptography.hazmat.primitives import serialization

    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return f"{PUBLIC_TAG} {base64.b64encode(raw).decode()}"


def parse_public(text: str) -> Any:
    """A public key object from ``ed25519 <base64>`` or the bare base64; SignatureError names a bad value."""
    m = _B64_KEY.match(text.strip())
    if not m:
        raise SignatureError(f"trusted key: {text.strip()[:60]!r} is not 'ed25519 <base64 of 32 bytes>'")
    raw = base64.b64decode(m.group(1))
    return _ed25519().Ed25519PublicKey.from_public_bytes(raw)


class ModelSigner:
    """Signs model statements with one ed25519 private key."""

    def __init__(self, private_key: Any):
        self.key = private_key
        self.public = public_text(private_key.public_key())

    @classmethod
    def generate(cls) -> ModelSigner:
        return cls(_ed25519().Ed25519PrivateKey.generate())

    @classmethod
    def load(cls, path: str | Path) -> ModelSigner:
        from cryptography.hazmat.primitives import serialization

        p = Path(path)
        try:
            key = serialization.load_pem_private_key(p.read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as e:
            raise SignatureError(f"signing key: cannot read {p}: {e}") from None
        if not isinstance(key, _ed25519().Ed25519PrivateKey):
            raise SignatureError(f"signing key: {p} is not an ed25519 private key")
        return cls(key)

    @classmethod
    def load_or_create(cls, path: str | Path) -> ModelSigner:
        """The key at `path`; a new pair (`path` and `path` with .pub) when there is none yet."""
        p = Path(path)
        if p.exists():
            return cls.load(p)
        signer = cls.generate()
        signer.save(p)
        return signer

    def save(self, path: str | Path) -> tuple[Path, Path]:
        """Write the private key (0600, never overwritten) and ``<path minus suffix>.pub``."""
        from cryptography.hazmat.primitives import serialization

        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        pem = self.key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # O_EXCL: never replace a key
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        pub = public_path(p)
        pub.write_text(self.public + "\n")
        return p, pub

    def sign(self, statement: bytes) -> str:
        return base64.b64encode(self.key.sign(statement)).decode()

    def sign_model(self, obj: Any) -> tuple[str, str]:
        """(signature, signer public key) for a record or announcement."""
        return self.sign(statement_of(obj)), self.public


def public_path(private_path: str | Path) -> Path:
    p = Path(private_path)
    return p.with_suffix(".pub")


def write_keypair(path: str | Path) -> tuple[Path, Path]:
    """A new key pair at `path` (private, 0600) and its .pub; refuses to overwrite an existing key."""
    p = Path(path)
    if p.exists():
        raise SignatureError(f"signing key: {p} already exists (delete it first to replace the key)")
    return ModelSigner.generate().save(p)


# --- verification ---------------------------------------------------------------------------------------------


class ModelTrust(BaseModel):
    """Which models a recognizer or labeler accepts (config field ``model_trust``)."""

    model_config = {"extra": "forbid"}
    trusted_keys: list[str] = Field(
        default_factory=list,
        description="public keys allowed to sign models: 'ed25519 <base64>' or the path of a .pub file",
    )
    allow_unsigned: bool = Field(
        False,
        description="development only: accept unsigned or untrusted models (the prefix is still checked)",
    )

    def verifier(self, prefix: str) -> ModelVerifier:
        return ModelVerifier(self, prefix)


class ModelVerifier:
    """Checks announcements and records against a `ModelTrust`; keys given as paths are read on first use."""

    def __init__(self, trust: ModelTrust, prefix: str):
        self.trust = trust
        self.registry_prefix = f"{prefix}/models/registry/"
        self._loaded: dict[str, Any] = {}  # config entry -> key object, once readable

    def _trusted(self) -> dict[str, Any]:
        """{public key text: key} of the configured keys that can be read now."""
        for entry in self.trust.trusted_keys:
            if entry in self._loaded:
                continue
            text = entry
            if not entry.strip().startswith(PUBLIC_TAG) and not _B64_KEY.match(entry.strip()):
                # a path: read it (again) until it exists
                try:
                    text = Path(entry).read_text().strip()
                except OSError:
                    continue
            self._loaded[entry] = parse_public(text)
        return {public_text(k): k for k in self._loaded.values()}

    def check_fetch_key(self, fetch_key: str) -> None:
        rest = fetch_key[len(self.registry_prefix) :] if fetch_key.startswith(self.registry_prefix) else ""
        if not rest or "/" in rest or "*" in rest or "$" in rest:
            raise SignatureError(
                f"fetch_key: {fetch_key!r} is not a version under {self.registry_prefix}; refused"
            )

    def check(self, obj: Any, signature: str | None = None, signer: str | None = None) -> str:
        """Verify `obj`'s statement; returns the signer's key text ('' when unsigned and allowed)."""
        signature = obj.signature if signature is None else signature
        signer = obj.signer if signer is None else signer
        if not signature:
            if self.trust.allow_unsigned:
                return ""
            raise SignatureError(f"model {obj.version!r}: not signed (set model_trust.trusted_keys)")
        keys = self._trusted()
        if not keys:
            if self.trust.allow_unsigned:
                return ""
            raise SignatureError(
                f"model {obj.version!r}: no trusted key is configured (model_trust.trusted_keys)"
            )
        key = keys.get(signer.strip()) if signer else None
        candidates = [key] if key is not None else ([] if signer else list(keys.values()))
        if not candidates:
            if self.trust.allow_unsigned:
                return ""
            raise SignatureError(f"model {obj.version!r}: signed by {signer[:20]}..., which is not trusted")
        try:
            sig = base64.b64decode(signature, validate=True)
        except (binascii.Error, ValueError):
            raise SignatureError(f"model {obj.version!r}: signature is not base64") from None
        from cryptography.exceptions import InvalidSignature

        statement = statement_of(obj)
        for k in candidates:
            try:
                k.verify(sig, statement)
                return public_text(k)
            except InvalidSignature:
                continue
        if self.trust.allow_unsigned:
            return ""
        raise SignatureError(
            f"model {obj.version!r}: the signature does not match its version/sha256/classes"
        )

    def check_announcement(self, ann: Any, default_fetch_key: str) -> str:
        """Prefix and signature of an announcement, before anything is fetched."""
        self.check_fetch_key(ann.fetch_key or default_fetch_key)
        return self.check(ann)

    def screen(self, ann: Any, default_fetch_key: str) -> str:
        """'' when `check_announcement` passes, else why not (for the caller to log and count)."""
        try:
            self.check_announcement(ann, default_fetch_key)
        except SignatureError as e:
            return str(e)
        return ""


def check_blob(blob: bytes, obj: Any) -> None:
    """The downloaded bytes are the ones the (verified) statement names."""
    digest = hashlib.sha256(blob).hexdigest()
    if not obj.sha256 or digest != obj.sha256.lower() or len(blob) != int(obj.size_bytes):
        raise SignatureError(
            f"model {obj.version!r}: the weights ({len(blob)} bytes, sha256 {digest[:12]}...) are not the "
            f"signed ones ({obj.size_bytes} bytes, {str(obj.sha256)[:12]}...)"
        )
