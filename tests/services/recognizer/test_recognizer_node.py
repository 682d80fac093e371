"""Recognizer node on the in-memory bus: hot swap under a stream loses nothing, rollback, keep-newest, features."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import torch
from fixtures.net import wait_until
from fixtures.signing import signed, trust

from common.bus import Delivery, MemoryBus, MemoryNetwork
from common.messages import Ack, FeatureReply, FeatureRequest, ModelAnnouncement, SemanticResult, WeightsChunk
from common.model.checkpoint import checkpoint_to_bytes, sha256_hex
from common.model.nets import build_model
from common.protocols import registry as registry_protocol
from common.protocols.registry import RegistryClient
from services.recognizer.core import DEFAULT_VERSION_UNTRAINED, RecognizerConfig
from services.recognizer.node import RecognizerNode, RecognizerNodeConfig, request_rollback
from services.recognizer.priority import LiveFirst
from synth.proposals import make_proposal, make_set

torch.set_num_threads(1)
CHUNK = 100_000  # small chunks so that the chunked fetch path is exercised


def serve_registry(bus: MemoryBus, version: str, blob: bytes, key: str | None = None) -> list[int]:
    """A one-model registry on the registry protocol's server helper (the trainer's RegistryServer does the
    same over its ModelRegistry); returns the chunk indices asked, in order."""
    n = -(-len(blob) // CHUNK)
    asked: list[int] = []

    def on_chunk(_version: str, req) -> WeightsChunk:
        asked.append(req.index)
        data = blob[req.index * CHUNK : (req.index + 1) * CHUNK]
        return WeightsChunk(
            version=version,
            index=req.index,
            num_chunks=n,
            chunk_bytes=CHUNK,
            size_bytes=len(blob),
            sha256=sha256_hex(blob),
            data=data,
        )

    bus.serve(key or bus.keys.model_fetch(version), registry_protocol.weights_server(bus.codec, on_chunk))
    return asked


def start_node(net: MemoryNetwork, **over) -> RecognizerNode:
    cfg = RecognizerNodeConfig(
        instance="rec0",
        net=RecognizerConfig(arch="lite", batch_size=8),
        **{"fetch_deployed_on_start": False, "model_trust": trust(), **over},
    )
    node = RecognizerNode(MemoryBus(network=net), cfg)
    node.run_in_thread()
    return node


def collect(sub, n: int, timeout: float = 30.0) -> list[tuple[float, SemanticResult]]:
    out = []
    deadline = time.time() + timeout
    while len(out) < n and time.time() < deadline:
        m = sub.recv(0.5)
        if m is not None:
            out.append((time.time(), m))
    return out


@pytest.fixture()
def net():
    return MemoryNetwork()


def test_hot_swap_under_stream_loses_nothing_and_rollback(net: MemoryNetwork) -> None:
    client = MemoryBus(network=net)
    torch.manual_seed(1)
    blob = checkpoint_to_bytes(
        build_model("lite", ["x", "y", "z"]), {"version": "v0001", "rgb_init": "synthetic"}
    )
    serve_registry(client, "v0001", blob)
    node = start_node(net, keep_newest=False, queue_depth=256)
    try:
        results = client.subscribe(
            client.keys.semantic("cam0"), SemanticResult, Delivery.RELIABLE, depth=1000
        )
        pub = client.publisher(client.keys.proposals("cam0"), type(make_set([])))
        announce = client.publisher(client.keys.model_announce(), ModelAnnouncement)
        props = [make_proposal(i, (2 + 8 * i, 2, 8 + 8 * i, 20)) for i in range(4)]
        v1 = ModelAnnouncement(
            version="v0001",
            arch="lite",
            classes=["x", "y", "z"],
            fetch_key=client.keys.model_fetch("v0001"),
            sha256=sha256_hex(blob),
            size_bytes=len(blob),
        )
        n = 50
        for seq in range(n):
            pub.put(make_set(props, seq=seq))
            if seq == 15:
                announce.put(signed(v1))
            time.sleep(0.01)
        got = collect(results, n)
        seqs = [m.seq for _, m in got]
        assert seqs == list(range(n)), "a message was lost or reordered across the swap"
        versions = [m.model_version for _, m in got]
        assert versions[0] == DEFAULT_VERSION_UNTRAINED and versions[-1] == "v0001"
        k = versions.index("v0001")
        assert set(versions[:k]) == {DEFAULT_VERSION_UNTRAINED} and set(versions[k:]) == {
            "v0001"
        }  # one clean switch
        assert all(m.model_is_default for _, m in got[:k]) and not any(m.model_is_default for _, m in got[k:])
        assert got[k][1].classes == ["x", "y", "z"] and len(got[k][1].results[0].probabilities) == 3
        # no pause longer than a batch: the switch frame took no longer than the slowest frame before it + slack
        gaps = np.diff([t for t, _ in got])
        assert gaps.max() < 2.0
        assert node.swap_log and node.swap_log[0]["to"] == "v0001"

        # rollback through the control queryable (what `weaksight recognizer rollback` sends)
        acks = request_rollback(client, "rec0")
        assert acks[0].ok and DEFAULT_VERSION_UNTRAINED in acks[0].detail
        pub.put(make_set(props, seq=n))
        ((_, after),) = collect(results, 1)
        assert after.seq == n and after.model_version == DEFAULT_VERSION_UNTRAINED and after.model_is_default
        # and a rollback announcement naming the version returns to it without fetching again
        announce.put(signed(v1.model_copy(update={"action": "rollback", "fetch_key": ""})))
        time.sleep(0.5)
        pub.put(make_set(props, seq=n + 1))
        ((_, again),) = collect(results, 1)
        assert again.model_version == "v0001"
        assert node.counters.get("models_loaded") == 1
    finally:
        node.stop()
        time.sleep(0.3)


def test_keep_newest_skips_and_counts(net: MemoryNetwork) -> None:
    client = MemoryBus(network=net)
    node = start_node(net)  # keep_newest=True
    try:
        results = client.subscribe(
            client.keys.semantic("cam0"), SemanticResult, Delivery.RELIABLE, depth=1000
        )
        pub = client.publisher(client.keys.proposals("cam0"), type(make_set([])))
        props = [make_proposal(i, (2 + 8 * i, 2, 8 + 8 * i, 20)) for i in range(6)]
        n = 40
        for seq in range(n):
            pub.put(make_set(props, seq=seq))
        got = collect(results, n, timeout=3.0)
        seqs = [m.seq for _, m in got]
        assert seqs[-1] == n - 1  # the newest is always handled
        assert seqs == sorted(seqs)
        assert node.skipped > 0 and len(seqs) + node.skipped == n
        assert node.status().skipped == node.skipped
    finally:
        node.stop()
        time.sleep(0.3)


def test_feature_queryable(net: MemoryNetwork) -> None:
    client = MemoryBus(network=net)
    node = start_node(net, follow_announcements=False)
    try:
        rgb = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)
        depth = np.full((3, 32, 32), 900, np.uint16)
        req = FeatureRequest(proposal_ids=["a", "b", "c"], rgb_crops=rgb, depth_crops=depth)
        rep = client.request_one(client.keys.features("rec0"), req, FeatureReply)
        assert rep.error == "" and rep.request_id == req.request_id
        assert rep.features.shape == (3, 512) and rep.features.dtype == np.float16
        assert tuple(rep.block_dims) == (256, 256) and rep.model_version == DEFAULT_VERSION_UNTRAINED
        assert np.allclose(rep.features, node.core.features(rgb, depth, 0.001), atol=1e-3)
        # a sender without our checks (the contract refuses it at construction, tests/common/test_limits.py)
        bad = FeatureRequest.model_construct(rgb_crops=rgb, depth_crops=depth.astype(np.int32))
        rep = client.request_one(client.keys.features("rec0"), bad, FeatureReply)
        assert "depth_crops" in rep.error and rep.features.shape[0] == 0
    finally:
        node.stop()
        time.sleep(0.3)


def test_live_first_holds_bulk_work_while_a_frame_is_recognised() -> None:
    gate = LiveFirst(max_wait_s=30.0)
    gate.wait()  # no frame in progress: no wait
    done = threading.Event()

    def batch() -> None:
        gate.wait()
        done.set()

    with gate.live():
        t = threading.Thread(target=batch)
        t.start()
        assert not done.wait(0.3)  # held while the frame is in progress
    assert done.wait(5.0)  # and released when it ends
    t.join()
    assert (gate.waits, gate.timeouts) == (1, 0)
    short = LiveFirst(max_wait_s=0.01)
    with short.live():
        short.wait()  # a frame that never ends: the batch runs after max_wait_s
    assert (short.waits, short.timeouts) == (1, 1)
    never = LiveFirst(max_wait_s=0.0)
    with never.live():
        never.wait()
    assert never.waits == 0


def test_live_first_waits_for_the_stream_to_pause() -> None:
    now = [100.0]
    gate = LiveFirst(max_wait_s=30.0, quiet_s=0.25, clock=lambda: now[0])
    with gate.live():
        pass  # a frame ended at t = 100
    done = threading.Event()
    t = threading.Thread(target=lambda: (gate.wait(), done.set()))
    t.start()
    assert not done.wait(0.3)  # the clock has not moved since the frame ended: not quiet yet
    now[0] = 100.3  # the stream has paused for 0.3 s
    assert done.wait(5.0)
    t.join()
    assert (gate.waits, gate.timeouts) == (1, 0)
    gate.wait()  # quiet already: no wait
    assert gate.waits == 1


def test_a_feature_request_waits_for_the_live_frame_batch_by_batch(net: MemoryNetwork) -> None:
    client = MemoryBus(network=net)
    node = start_node(net, follow_announcements=False, feature_yield_s=30.0)
    try:
        rgb = np.random.default_rng(1).integers(0, 255, (20, 32, 32, 3), dtype=np.uint8)
        depth = np.full((20, 32, 32), 900, np.uint16)
        calls = []
        feats, _, _ = node.core.features_with_version(rgb, depth, 0.001, between=lambda: calls.append(1))
        assert len(calls) == 3  # before each batch of 8
        assert np.array_equal(feats, node.core.features(rgb, depth, 0.001))
        replies: list[FeatureReply] = []
        req = FeatureRequest(proposal_ids=[str(i) for i in range(20)], rgb_crops=rgb, depth_crops=depth)
        ask = threading.Thread(
            target=lambda: replies.append(client.request_one(client.keys.features("rec0"), req, FeatureReply))
        )
        with node.live_first.live():  # a live frame in progress
            ask.start()
            wait_until(lambda: node.live_first.waits == 1, 10.0)
            time.sleep(0.2)
            assert not replies  # held (up to feature_yield_s) while the frame is in progress
        ask.join(10.0)
        assert replies and np.array_equal(replies[0].features, feats)
        assert node.status().counters["feature_batches_waited"] >= 1
        # answered on the node's own feature thread, feature_nice (10) below the node's other threads
        (worker,) = [t for t in threading.enumerate() if t.name == "recognizer-features"]
        mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert os.getpriority(os.PRIO_PROCESS, worker.native_id) == min(19, mine + 10)
    finally:
        node.stop()
        time.sleep(0.3)


def test_fetch_rejects_bad_sha(net: MemoryNetwork) -> None:
    client = MemoryBus(network=net)
    blob = checkpoint_to_bytes(build_model("lite", ["x"]), {"version": "v0003"})
    serve_registry(client, "v0003", blob)
    fetch = RegistryClient(client)
    data, rec = fetch.fetch_bytes(client.keys.model_fetch("v0003"))
    assert data == blob and rec.version == "v0003"
    with pytest.raises(RuntimeError, match="sha256"):
        fetch.fetch_bytes(client.keys.model_fetch("v0003"), expected_sha256="0" * 64)
    with pytest.raises(RuntimeError, match="no reply"):
        fetch.fetch_bytes(client.keys.model_fetch("v0009"))


def test_fetch_from_the_trainers_registry_server(net: MemoryNetwork, tmp_path) -> None:
    """Integration with the trainer's real registry and its queryable (skipped if the trainer is absent)."""
    tnode = pytest.importorskip("services.trainer.node")
    treg = pytest.importorskip("services.trainer.registry")
    from common.model.checkpoint import save_checkpoint

    reg = treg.ModelRegistry(tmp_path / "reg")  # its own signing key: the recognizer must trust its .pub
    save_checkpoint(build_model("lite", ["x", "y"]), tmp_path / "m.pt", {"kind": "finetune"})
    rec = reg.register(tmp_path / "m.pt", treg.ModelRecord(version="", arch="lite", classes=["x", "y"]))
    reg.promote(rec.version)
    server_bus = MemoryBus(network=net)
    tnode.RegistryServer(server_bus, reg, chunk_bytes=50_000)
    node = start_node(
        net,
        fetch_deployed_on_start=True,
        model_trust={"trusted_keys": [str(tmp_path / "reg" / "signing.pub")]},
    )
    try:
        wait_until(
            lambda: node.core._staged is not None or node.core.active.version == rec.version,
            10,
            what="the deployed model staged",
        )
        node.core._current()
        assert node.core.active.version == rec.version and not node.core.active.is_default
        # and an announcement as the trainer publishes it on promote
        save_checkpoint(build_model("lite", ["x", "y", "z"]), tmp_path / "m2.pt", {"kind": "finetune"})
        rec2 = reg.register(
            tmp_path / "m2.pt", treg.ModelRecord(version="", arch="lite", classes=["x", "y", "z"])
        )
        ann = tnode.announcement(reg.promote(rec2.version), server_bus.keys)
        server_bus.publisher(server_bus.keys.model_announce(), ModelAnnouncement).put(ann)
        wait_until(lambda: node.core._staged is not None, 20, what="the announced model staged")
        node.core._current()
        assert node.core.active.version == rec2.version and node.core.active.classes == ["x", "y", "z"]
    finally:
        node.stop()
        time.sleep(0.3)


def test_a_deploy_whose_announcement_was_lost_is_caught_up_from_the_registry(
    net: MemoryNetwork, tmp_path
) -> None:
    """The registry deploys a version and no announcement arrives (a link down under load): the periodic check
    follows it; a rollback asked of this recognizer alone is not undone by the next checks."""
    tnode = pytest.importorskip("services.trainer.node")
    treg = pytest.importorskip("services.trainer.registry")
    from common.model.checkpoint import save_checkpoint

    reg = treg.ModelRegistry(tmp_path / "reg")
    versions = []
    for i, classes in enumerate((["x", "y"], ["x", "y", "z"])):
        save_checkpoint(build_model("lite", classes), tmp_path / f"m{i}.pt", {"kind": "finetune"})
        versions.append(
            reg.register(tmp_path / f"m{i}.pt", treg.ModelRecord(version="", arch="lite", classes=classes))
        )
    reg.promote(versions[0].version)
    tnode.RegistryServer(MemoryBus(network=net), reg, chunk_bytes=50_000)
    node = start_node(
        net,
        fetch_deployed_on_start=True,
        deployed_check_s=0.2,
        model_trust={"trusted_keys": [str(tmp_path / "reg" / "signing.pub")]},
    )

    def running(version: str) -> bool:
        node.core._current()  # a staged model becomes active at the next frame
        return node.core.active.version == version

    try:
        wait_until(lambda: running(versions[0].version), 10, what="the deployed model at start")
        reg.promote(versions[1].version)  # deployed, never announced
        wait_until(lambda: running(versions[1].version), 20, what="the unannounced deploy followed")
        assert node.counters.get("deploys_caught_up") == 1
        node._on_rollback({})  # this recognizer only: the registry still says versions[1]
        assert running(versions[0].version)
        time.sleep(1.0)  # five more checks
        assert running(versions[0].version) and node.counters.get("deploys_caught_up") == 1
    finally:
        node.stop()
        time.sleep(0.3)


def test_the_deployed_check_asks_the_registry_once_per_interval(net: MemoryNetwork) -> None:
    node = start_node(net, deployed_check_s=0.5)  # no registry on this bus: every check fails fast
    calls: list[float] = []
    show = node.registry.show
    node.registry.show = lambda version: calls.append(time.monotonic()) or show(version)
    try:
        time.sleep(2.0)
    finally:
        node.stop()
        time.sleep(0.3)
    # not at every 0.2 s wake-up of the announcement loop: at most one check per 0.5 s
    assert 1 <= len(calls) <= 5 and all(np.diff(calls) >= 0.45), calls


def test_untrusted_models_are_counted_and_never_loaded(net: MemoryNetwork) -> None:
    """What an attacker on the bus tries: weights from its own key, unsigned or self-signed announcements,
    other bytes than the signed ones, a control deploy of an unsigned record. Nothing is loaded; each is
    counted in models_refused (or errors, for the bytes that fail the sha256 check during the download)."""
    from common.signing import ModelSigner

    client = MemoryBus(network=net)
    good = checkpoint_to_bytes(build_model("lite", ["x", "y"]), {"version": "v0005"})
    evil = checkpoint_to_bytes(build_model("lite", ["evil"]), {"version": "v0005"})
    outside = serve_registry(client, "v0005", evil, key="attacker/weights")
    inside = serve_registry(client, "v0005", good)
    node = start_node(net)
    base = dict(
        version="v0005", arch="lite", classes=["x", "y"], sha256=sha256_hex(good), size_bytes=len(good)
    )
    announce = client.publisher(client.keys.model_announce(), ModelAnnouncement)
    # one sender each: the node's inbox keeps the newest announcement per publisher, so all four are screened
    senders = [MemoryBus(network=net) for _ in range(4)]
    try:
        for sender, msg in zip(
            senders,
            [
                signed(ModelAnnouncement(**base, fetch_key="attacker/weights")),
                ModelAnnouncement(**base, fetch_key=client.keys.model_fetch("v0005")),  # unsigned
                signed(ModelAnnouncement(**base), ModelSigner.generate()),  # signed by a stranger
                ModelAnnouncement(version="", action="rollback", arch="lite", classes=[]),
            ],
            strict=True,
        ):
            sender.publisher(client.keys.model_announce(), ModelAnnouncement).put(msg)
        wait_until(lambda: node.counters.get("models_refused", 0) >= 4, 10, what="four refusals")
        assert outside == [] and inside == [], "a refused announcement must not even be fetched"
        # the signed statement names the good bytes; a registry answering with others fails the download
        bad = dict(base, sha256=sha256_hex(evil), size_bytes=len(evil))
        serve_registry(client, "v0006", good)
        announce.put(signed(ModelAnnouncement(**{**bad, "version": "v0006"})))
        wait_until(lambda: node.errors >= 5, 10, what="the mismatching download refused")
        # a control deploy has no signature: the registry's record must carry one (this fake registry's has none)
        ack = client.request_one(
            client.keys.recognizer_control("rec0") + "?action=deploy;version=v0005", None, Ack
        )
        assert ack.ok
        wait_until(
            lambda: node.counters.get("models_refused", 0) >= 5, 10, what="the unsigned record refused"
        )
        assert node.core.active.is_default and node.core._staged is None
        assert node.counters.get("models_loaded", 0) == 0
        assert node.status().counters["models_refused"] == 5 and "not signed" in node.status().last_error
        # the trainer's signed announcement still goes through
        announce.put(signed(ModelAnnouncement(**base)))
        wait_until(lambda: node.counters.get("models_loaded", 0) == 1, 20, what="the signed model loaded")
    finally:
        for sender in senders:
            sender.close()
        node.stop()
        time.sleep(0.3)
