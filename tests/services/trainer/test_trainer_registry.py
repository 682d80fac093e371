"""Model registry: immutable versions, metadata, promote / rollback, chunked fetch over the bus and Zenoh."""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures.net import loopback_config

from common.bus import MemoryBus, MemoryNetwork, ZenohBus
from common.messages import ModelAnnouncement
from common.model.checkpoint import load_checkpoint, save_checkpoint
from common.model.nets import build_model
from common.protocols.base import Refused
from common.protocols.registry import RegistryClient
from services.trainer.node import RegistryServer
from services.trainer.registry import ModelRecord, ModelRegistry, RegistryError, sha256_file

torch.set_num_threads(1)


def lite_file(tmp: Path, name="m.pt") -> Path:
    torch.manual_seed(0)
    p = tmp / name
    save_checkpoint(build_model("lite", ["a", "b"]), p, {"rgb_init": "random"})
    return p


def rec(**kw) -> ModelRecord:
    return ModelRecord(version="", arch="lite", classes=["a", "b"], **kw)


def test_register_is_versioned_immutable_and_durable(tmp_path: Path):
    reg = ModelRegistry(tmp_path / "reg")
    src = lite_file(tmp_path)
    r1 = reg.register(src, rec(job_id="j1", snapshot_id="s1", metrics={"val_acc": 0.9}, rgb_init="synthetic"))
    r2 = reg.register(src, rec(job_id="j2"))
    assert (r1.version, r2.version) == ("v0001", "v0002")
    assert r1.sha256 == sha256_file(src) and r1.size_bytes == src.stat().st_size
    # read-only artifacts, verifiable
    mode = reg.path("v0001").stat().st_mode
    assert not mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
    assert reg.verify("v0001")
    # a fresh registry object on the same folder sees everything (durable on disk)
    again = ModelRegistry(tmp_path / "reg")
    shown = again.show("v0001")
    assert shown.job_id == "j1" and shown.snapshot_id == "s1" and shown.metrics == {"val_acc": 0.9}
    assert shown.rgb_init == "synthetic" and shown.classes == ["a", "b"] and shown.arch == "lite"
    assert [r.version for r in again.list()] == ["v0001", "v0002"]
    model, meta = load_checkpoint(again.path("v0002"))
    assert model.classes == ["a", "b"]
    with pytest.raises(RegistryError, match="v0009"):
        again.show("v0009")
    with pytest.raises(RegistryError, match="arch"):
        reg.register(src, ModelRecord(version="", arch="big", classes=["a"]))


def test_promote_rollback_and_parent(tmp_path: Path):
    reg = ModelRegistry(tmp_path)
    src = lite_file(tmp_path)
    v1 = reg.register(src, rec()).version
    assert reg.deployed() is None
    reg.promote(v1)
    r2 = reg.register(src, rec())
    assert r2.parent == v1  # parent defaults to the deployed version
    reg.promote(r2.version)
    v3 = reg.register(src, rec()).version
    reg.promote(v3)
    assert reg.deployed() == v3
    assert reg.rollback().version == r2.version
    assert reg.rollback().version == v1
    with pytest.raises(RegistryError, match="rollback"):
        reg.rollback()
    assert reg.rollback(v3).version == v3 and reg.deployed() == v3
    assert [h["action"] for h in reg.history()].count("rollback") == 3


def test_chunks_reassemble_to_the_file(tmp_path: Path):
    reg = ModelRegistry(tmp_path)
    src = tmp_path / "blob.pt"
    src.write_bytes(np.random.default_rng(0).bytes(10_000))
    v = reg.register(src, rec()).version
    d = reg.describe(v, chunk_bytes=3000)
    assert d["num_chunks"] == 4
    data = b"".join(reg.read_chunk(v, i, 3000) for i in range(4))
    assert data == src.read_bytes()
    with pytest.raises(RegistryError, match="chunk"):
        reg.read_chunk(v, 4, 3000)


def test_fetch_and_api_over_the_memory_bus(tmp_path: Path):
    net = MemoryNetwork()
    server_bus, client_bus = MemoryBus(network=net), MemoryBus(network=net)
    reg = ModelRegistry(tmp_path / "reg")
    src = lite_file(tmp_path)
    v = reg.register(src, rec()).version
    anns = client_bus.subscribe(client_bus.keys.model_announce(), ModelAnnouncement)
    srv = RegistryServer(server_bus, reg, chunk_bytes=64 * 1024)
    client = RegistryClient(client_bus)
    got = client.fetch_file(client_bus.keys.model_fetch(v), tmp_path / "out" / "m.pt")
    assert (tmp_path / "out" / "m.pt").read_bytes() == src.read_bytes() and got.version == v
    assert client.promote(v).version == v and reg.deployed() == v
    a = anns.recv(2.0)
    assert (
        a is not None
        and a.version == v
        and a.action == "deploy"
        and a.fetch_key == client_bus.keys.model_fetch(v)
    )
    listed = client.list()
    assert [m.version for m in listed.models] == [v] and listed.deployed == v
    assert client.show("deployed").sha256 == reg.show(v).sha256
    with pytest.raises(Refused, match="v0042"):
        client.fetch_file(client_bus.keys.model_fetch("v0042"), tmp_path / "out" / "bad.pt")
    assert not (tmp_path / "out" / "bad.pt").exists()
    with pytest.raises(Refused, match="v0042"):
        client.rollback("v0042")
    srv.close()


def test_model_fetched_over_zenoh_equals_the_registered_file(tmp_path: Path, endpoint: str):
    reg = ModelRegistry(tmp_path / "reg")
    src = lite_file(tmp_path)
    # a larger artifact too, so that the transfer takes many chunks
    big = tmp_path / "big.pt"
    big.write_bytes(src.read_bytes() + os.urandom(3 * 1024 * 1024 + 17))
    v_small = reg.register(src, rec()).version
    v_big = reg.register(big, rec()).version
    server = ZenohBus(loopback_config(listen=[endpoint]))
    client = ZenohBus(loopback_config(connect=[endpoint]))
    try:
        srv = RegistryServer(server, reg, chunk_bytes=512 * 1024)
        deadline = time.time() + 10
        while True:  # wait until the peers have linked
            try:
                out = RegistryClient(client, timeout=5).fetch_file(
                    client.keys.model_fetch(v_small), tmp_path / "got_small.pt"
                )
                break
            except Exception:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)
        assert (tmp_path / "got_small.pt").read_bytes() == reg.path(v_small).read_bytes()
        assert out.sha256 == reg.show(v_small).sha256
        RegistryClient(client, timeout=10).fetch_file(client.keys.model_fetch(v_big), tmp_path / "got_big.pt")
        assert (tmp_path / "got_big.pt").read_bytes() == reg.path(v_big).read_bytes()
        m, _ = load_checkpoint(tmp_path / "got_small.pt")
        assert m.classes == ["a", "b"]
        srv.close()
    finally:
        client.close()
        server.close()


def test_the_deployed_alias_fetches_the_deployed_file(tmp_path: Path):
    net = MemoryNetwork()
    server_bus, client_bus = MemoryBus(network=net), MemoryBus(network=net)
    reg = ModelRegistry(tmp_path / "reg")
    v = reg.register(lite_file(tmp_path), rec()).version
    reg.promote(v)
    srv = RegistryServer(server_bus, reg, chunk_bytes=100_000)
    blob, record = RegistryClient(client_bus).fetch_bytes(client_bus.keys.model_fetch("deployed"))
    assert blob == reg.path(v).read_bytes() and record.version == v
    srv.close()


def test_every_artifact_is_signed_with_the_registry_key(tmp_path: Path):
    """register signs (key made under the registry unless given), the signature verifies with the .pub, a
    record changed on disk no longer verifies, and one written before signing is signed when read."""
    import json

    from common.signing import ModelTrust, write_keypair

    key, pub = write_keypair(tmp_path / "keys" / "model.key")
    reg = ModelRegistry(tmp_path / "reg", signing_key=key)
    assert not (tmp_path / "reg" / "signing.key").exists()
    r1 = reg.register(lite_file(tmp_path), rec())
    assert r1.signature and r1.signer == pub.read_text().strip()
    verifier = ModelTrust(trusted_keys=[str(pub)]).verifier("weaksight")
    assert verifier.check(reg.show("v0001")) == r1.signer and reg.verify("v0001")
    meta = reg.models / "v0001" / "meta.json"
    os.chmod(meta, 0o644)
    d = json.loads(meta.read_text())
    meta.write_text(json.dumps({**d, "classes": ["a", "attacker"]}))
    assert not reg.verify("v0001")
    meta.write_text(json.dumps({**d, "signature": "", "signer": ""}))  # a version from before signing
    assert verifier.check(reg.show("v0001")) == r1.signer
    default = ModelRegistry(tmp_path / "reg2")  # no key given: one is made beside the registry
    assert (tmp_path / "reg2" / "signing.key").exists() and (tmp_path / "reg2" / "signing.pub").exists()
    assert default.signer.public != r1.signer
