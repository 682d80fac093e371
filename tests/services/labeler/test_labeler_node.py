"""The labeler node over the bus: reliable ingest, acknowledged API, LabelEvents/TrainJobs, the job queue,
crops for trainers, feature requests to a recognizer and recompute on a model deploy."""

from __future__ import annotations

import json
import os
import threading

import numpy as np
import pytest
import torch
from fixtures.labeler import FAKE_FEATURES_ALPHA_BOUND, fake_feature_fn
from fixtures.net import free_port, loopback_config, wait_until
from fixtures.paths import REPO_ROOT
from fixtures.signing import signed, trust

from common.bus import BusConfig, Delivery, MemoryBus, MemoryNetwork, ZenohBus
from common.messages import (
    FeatureReply,
    FeatureRequest,
    LabelEvent,
    ModelAnnouncement,
    ModelInfo,
    ProposalSet,
    TrainJob,
)
from services.labeler.api import RemoteLabeler
from services.labeler.core import Labeler, LabelerSettings
from services.labeler.node import LabelerConfig, LabelerNode
from services.labeler.store import LabelerError
from synth.proposals import fake_proposal_set

torch.set_num_threads(1)  # two shared cores: idle BLAS/torch threads only fight each other


class FakeRecognizer:
    """Answers FeatureRequests like a recognizer, with a model version the test can switch."""

    def __init__(self, bus, version: str = "rec-v1"):
        self.version, self.requests = version, 0
        self.fns = {}
        self.stop = bus.serve(bus.keys.features("fake"), self.answer, FeatureRequest)

    def fn(self):
        if self.version not in self.fns:
            self.fns[self.version] = fake_feature_fn(version=self.version, seed=len(self.fns) + 7)
        return self.fns[self.version]

    def answer(self, req):
        self.requests += 1
        m = req.msg
        f, v, dims = self.fn()(m.rgb_crops, m.depth_crops, m.depth_scale)
        return FeatureReply(request_id=m.request_id, model_version=v, features=f, block_dims=dims)


def model_record(version: str) -> ModelInfo:
    """A registry record of a produced model, signed as the trainer's registry signs it."""
    return signed(ModelInfo(version=version, arch="lite", classes=["cans"], sha256="cd" * 32, size_bytes=5))


@pytest.fixture
def world(tmp_path):
    net = MemoryNetwork()
    node_bus, other = MemoryBus(network=net), MemoryBus(network=net)
    rec = FakeRecognizer(other)
    cfg = LabelerConfig(
        store=tmp_path / "store",
        instance="t",
        web=False,
        durability="normal",
        gpc_max_iter=5,
        gpc_log_alpha_bound=FAKE_FEATURES_ALPHA_BOUND,
        recognizer="fake",
        feature_timeout_s=5,
        model_trust=trust(),
    )
    node = LabelerNode(node_bus, cfg)
    thread = node.run_in_thread()
    yield node, other, rec
    node.stop()
    thread.join(10)
    other.close()
    node_bus.close()


def test_reliable_ingest_stores_every_set_and_features_follow(world):
    node, bus, rec = world
    pub = bus.publisher(bus.keys.proposals("cam0"), ProposalSet, Delivery.RELIABLE)
    ids = []
    for s in range(40):
        pset, _ = fake_proposal_set(s, n=3)
        ids += [p.proposal_id for p in pset.proposals]
        pub.put(pset)
    pub.put(fake_proposal_set(5, n=3)[0])  # a re-delivery
    assert wait_until(lambda: node.core.store.count() == 120, 20)
    assert wait_until(lambda: node.counters.get("proposals_duplicate", 0) == 3, 5)
    assert {r.proposal_id for r in node.core.store.query()} == set(ids)
    # features are computed off the ingest path through the recognizer's queryable
    assert wait_until(
        lambda: node.core.features.current() is not None and node.core.features.current().n_valid() == 120, 20
    )
    assert node.core.features.current_version == "rec-v1" and rec.requests > 0
    assert node.core.report()["features_missing"] == 0


def test_api_label_list_undo_and_events(world):
    node, bus, _ = world
    client = RemoteLabeler(bus, timeout=10)
    events = bus.subscribe(bus.keys.labels(), LabelEvent, Delivery.RELIABLE)
    ack = client.api("ingest", fake_proposal_set(0, n=4)[0])
    assert len(ack["new"]) == 4
    assert client.api("ingest", fake_proposal_set(0, n=4)[0])["duplicate"] == ack["new"]
    ids = ack["new"]
    res = client.label(ids[:2], "cans", user="ann")
    assert res["n"] == 2 and node.core.store.get(ids[0]).label == "cans"  # committed before the ack
    ev = events.recv(5)
    assert ev.proposal_ids == ids[:2] and ev.label == "cans" and ev.source == "manual" and ev.user == "ann"
    listed = client.api("list", filter="unlabelled")
    assert listed["total"] == 2 and {i["proposal_id"] for i in listed["items"]} == set(ids[2:])
    shown = client.api("show", id=ids[0])
    assert shown["item"]["label"] == "cans" and len(shown["history"]) == 1
    client.api("undo")
    assert node.core.store.get(ids[0]).label is None
    ev = events.recv(5)
    assert ev.label is None and set(ev.proposal_ids) == set(ids[:2])
    # bad input: a clear error naming the value, nothing stored
    with pytest.raises(LabelerError, match="unknown proposal 'cam9/x/0/0'"):
        client.label(["cam9/x/0/0"], "cans", user="ann")
    with pytest.raises(LabelerError, match="unknown class 'banana'"):
        client.label(ids, "banana", user="ann")
    with pytest.raises(LabelerError, match="filter: expected one of"):
        client.api("list", filter="weird")
    with pytest.raises(LabelerError, match="limit: expected an integer"):
        client.api("list", limit="ten")
    assert node.core.store.query(labelled=True) == []


def test_propagate_enqueue_claim_fetch_crops_complete(world):
    node, bus, _ = world
    client = RemoteLabeler(bus, timeout=120)
    jobs = bus.subscribe(bus.keys.train_jobs(), TrainJob, Delivery.RELIABLE)
    truth = {}
    for s in range(10):
        pset, tr = fake_proposal_set(s, n=5)
        client.api("ingest", pset)
        truth.update({p.proposal_id: c for p, c in zip(pset.proposals, tr, strict=True)})
    manual = []
    for pid in truth:
        if sum(truth[m] == truth[pid] for m in manual) < 2:
            manual.append(pid)
    for pid in manual:
        client.label([pid], truth[pid], user="ann")
    rep = client.api("propagate", tau=0.7)
    assert rep["n_train"] == len(manual) and rep["gp_model_id"].startswith("gpc-")
    assert rep["n_assigned"] > 0 and rep["job_id"]
    job_msg = jobs.recv(5)
    assert job_msg.job_id == rep["job_id"] and job_msg.state == "queued"
    assert len(job_msg.samples) == len(manual) + rep["n_assigned"]

    job = client.claim("trainer-1", lease_s=30)
    assert job.job_id == rep["job_id"] and job.claimed_by == "trainer-1"
    assert jobs.recv(5).state == "claimed"
    items = list(client.crops(job.job_id, page=7))
    assert [i.proposal_id for i in items] == [s.proposal_id for s in job.samples]
    rgb = items[0].rgb
    assert isinstance(rgb, np.ndarray) and rgb.shape == (16, 16, 3) and items[0].depth.dtype == np.uint16
    np.testing.assert_array_equal(rgb, node.core.store.crops(node.core.store.get(items[0].proposal_id))[0])
    assert {i.source for i in items} == {"manual", "gp"}
    hb = client.heartbeat(job.job_id, "trainer-1")
    assert hb.lease_until > job.lease_until - 1
    with pytest.raises(LabelerError, match="not 'trainer-2'"):
        client.complete(job.job_id, "trainer-2", "m", model_record("m"))
    # the holder's name is not enough: another client calling itself trainer-1 has no lease token
    mallory = RemoteLabeler(bus, timeout=10)
    with pytest.raises(LabelerError, match="lease: the token does not match"):
        mallory.complete(job.job_id, "trainer-1", "v9999", model_record("v9999"))
    with pytest.raises(LabelerError, match="lease"):
        mallory.heartbeat(job.job_id, "trainer-1")
    # and the holder must show the produced model's signed record
    with pytest.raises(LabelerError, match="without its signed registry record"):
        client.complete(job.job_id, "trainer-1", "model-v2")
    forged = model_record("model-v2").model_copy(update={"sha256": "ee" * 32})
    with pytest.raises(LabelerError, match="signature does not match"):
        client.complete(job.job_id, "trainer-1", "model-v2", forged)
    assert node.counters.get("bad_requests", 0) == 5
    done = client.complete(job.job_id, "trainer-1", "model-v2", model_record("model-v2"))
    assert done.state == "done" and done.result_model == "model-v2"
    assert node.core.queue.get(job.job_id).result_model == "model-v2"
    assert jobs.recv(5).state == "done"
    assert client.claim("trainer-1") is None
    with pytest.raises(LabelerError, match="unknown job 'nope'"):
        list(client.crops("nope"))
    rows = client.jobs()
    assert rows[0]["state"] == "done"


def test_model_deploy_recomputes_every_stored_feature(world):
    node, bus, rec = world
    client = RemoteLabeler(bus, timeout=10)
    for s in range(6):
        client.api("ingest", fake_proposal_set(s, n=4)[0])
    assert wait_until(
        lambda: (
            node.core.features.current_version == "rec-v1" and node.core.features.current().n_valid() == 24
        ),
        20,
    )
    rec.version = "rec-v2"
    ann = bus.publisher(bus.keys.model_announce(), ModelAnnouncement, Delivery.RELIABLE)
    ann.put(
        signed(
            ModelAnnouncement(
                version="rec-v2", arch="lite", classes=list(node.core.classes), sha256="ab" * 32, size_bytes=9
            )
        )
    )
    assert wait_until(lambda: node.core.features.current_version == "rec-v2", 20)
    m2 = node.core.features.matrix_for("rec-v2")
    assert m2.n_valid() == 24
    assert not np.allclose(m2.get([0]), node.core.features.matrix_for("rec-v1").get([0]))
    # the recompute is background work: its thread runs feature_nice (10) below the others
    (worker,) = [t for t in threading.enumerate() if t.name == "labeler-features"]
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert os.getpriority(os.PRIO_PROCESS, worker.native_id) == min(19, mine + 10)


def test_over_zenoh_nothing_is_lost(tmp_path, endpoint):
    """Two real Zenoh sessions on loopback: a burst of proposal sets all reach the store; label by request."""
    node_bus = ZenohBus(loopback_config(listen=[endpoint], shared_memory=False))
    other = ZenohBus(loopback_config(connect=[endpoint], shared_memory=False))
    core = Labeler(tmp_path / "s", LabelerSettings(durability="full"))
    node = LabelerNode(
        node_bus, LabelerConfig(store=tmp_path / "s", web=False, features=False, ingest_depth=4), core=core
    )
    thread = node.run_in_thread()
    try:
        pub = other.publisher(other.keys.proposals("cam0"), ProposalSet, Delivery.RELIABLE)
        assert wait_until(lambda: pub.matching(), 10)
        for s in range(60):  # far more than the node's 4-deep inbox: BLOCK slows us down, nothing drops
            pub.put(fake_proposal_set(s, n=2)[0])
        assert wait_until(lambda: core.store.count() == 120, 30), core.store.count()
        client = RemoteLabeler(other, timeout=10)
        ids = [r.proposal_id for r in core.store.query(limit=3)]
        assert client.label(ids, "sponges", user="ann")["n"] == 3
        assert core.store.get(ids[2]).label == "sponges"
        assert node.status().dropped == 0
    finally:
        node.stop()
        thread.join(10)
        other.close()
        node_bus.close()


def test_cli_on_a_store_folder(tmp_path):
    from typer.testing import CliRunner

    from services.labeler.cli import app

    lab = Labeler(tmp_path / "s")
    ids = lab.store.ingest(fake_proposal_set(0, n=3)[0]).new
    lab.close()
    run = CliRunner().invoke
    s = ["--store", str(tmp_path / "s")]
    r = run(app, ["label", ids[0], ids[1], "--class", "cans", *s])
    assert r.exit_code == 0, r.output
    r = run(app, ["list", "--json", "--filter", "labelled", *s])
    assert r.exit_code == 0 and {i["proposal_id"] for i in json.loads(r.stdout)["items"]} == set(ids[:2])
    r = run(app, ["label", "no/such/id", "--class", "cans", *s])
    assert r.exit_code == 2 and "unknown proposal 'no/such/id'" in r.output
    bad = tmp_path / "bad.csv"
    bad.write_text("proposal_id,label\n" + ids[2] + ",cans,0.5\n")
    r = run(app, ["import", str(bad), *s])
    assert r.exit_code == 2 and "line 2: expected 2 fields, got 3" in r.output
    r = run(app, ["undo", *s])
    assert r.exit_code == 0 and "2 proposals" in r.output
    out = tmp_path / "c.json"
    r = run(app, ["export-coco", str(out), "--include-unlabelled", *s])
    assert r.exit_code == 0 and len(json.loads(out.read_text())["annotations"]) == 3
    r = run(app, ["propagate", *s])
    assert r.exit_code == 2 and "no features stored yet" in r.output


def test_features_from_the_real_recognizer_node(tmp_path):
    """The labeler's FeatureRequests against services.recognizer's node (default lite model), in memory."""
    from services.recognizer.node import RecognizerNode, RecognizerNodeConfig

    net = MemoryNetwork()
    rbus, lbus = MemoryBus(network=net), MemoryBus(network=net)
    rnode = RecognizerNode(rbus, RecognizerNodeConfig(instance="r0", fetch_deployed_on_start=False))
    rthread = rnode.run_in_thread()
    cfg = LabelerConfig(store=tmp_path / "s", instance="l0", web=False, durability="normal", recognizer="r0")
    node = LabelerNode(lbus, cfg)
    thread = node.run_in_thread()
    try:
        client = RemoteLabeler(rbus, timeout=10)
        for s in range(3):
            client.api("ingest", fake_proposal_set(s, n=4, crop=32)[0])
        assert wait_until(
            lambda: node.core.features.current() is not None and node.core.features.current().n_valid() == 12,
            30,
        ), node.last_error
        fm = node.core.features.current()
        assert fm.model_version == rnode.core.model_version and sum(fm.block_dims) == fm.dim
        assert np.isfinite(fm.get(list(range(12))).astype(np.float32)).all()
    finally:
        node.stop()
        rnode.stop()
        thread.join(10)
        rthread.join(10)
        lbus.close()
        rbus.close()


NODE_SCRIPT = """
import sys
from pathlib import Path
from common.bus import BusConfig, ZenohBus
from services.labeler.node import LabelerConfig, LabelerNode
bus = ZenohBus(BusConfig(listen=[sys.argv[2]], multicast_scouting=False, shared_memory=False))
cfg = LabelerConfig(store=Path(sys.argv[1]), web=False, features=False, durability="full", instance="k9")
LabelerNode(bus, cfg).run()
"""


def test_node_killed_mid_burst_keeps_every_acked_set(tmp_path):
    """Ingest requests over Zenoh, the labeler process SIGKILLed mid-burst: every acknowledged set is stored."""
    import os
    import signal
    import subprocess
    import sys

    from services.labeler.store import ProposalStore

    root = REPO_ROOT
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(root))
    proc = subprocess.Popen(
        [sys.executable, "-c", NODE_SCRIPT, str(tmp_path / "s"), ep],
        env=env,
        cwd=root,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    bus = ZenohBus(BusConfig(connect=[ep], multicast_scouting=False, shared_memory=False))
    acked: list[str] = []
    stop = threading.Event()

    def burst() -> None:  # keeps sending while the node is killed: a request is in flight at the kill
        client = RemoteLabeler(bus, timeout=3)
        seq = 0
        while not stop.is_set():
            try:
                acked.extend(client.api("ingest", fake_proposal_set(seq, n=3)[0])["new"])
            except Exception:
                return
            seq += 1

    sender = threading.Thread(target=burst, daemon=True)
    try:
        assert wait_until(lambda: bool(bus.alive(bus.keys.alive("labeler", "k9"))), 60, 0.2)
        sender.start()
        assert wait_until(lambda: len(acked) >= 60, 60, 0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        stop.set()
        sender.join(10)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
        bus.close()
    store = ProposalStore(tmp_path / "s")
    assert store.integrity_check() == "ok"
    stored = {r.proposal_id for r in store.query()}
    assert set(acked) <= stored
    store.close()


def test_local_and_remote_api_give_the_same_answers(world):
    """One labeler API: the node answers the bus by calling a LocalLabeler, so both sides agree."""
    from services.labeler.api import LocalLabeler

    node, bus, _ = world
    remote, local = RemoteLabeler(bus, timeout=10), LocalLabeler(node.core)
    ids = remote.ingest(fake_proposal_set(0, n=4)[0])["new"]
    remote.label(ids[:2], "cans", user="ann")
    local.capture("vid0", "cans")

    def same(a, b):
        assert json.loads(json.dumps(a, default=str)) == json.loads(json.dumps(b, default=str))

    same(remote.list_items(filter="labelled"), local.list_items(filter="labelled"))
    same(remote.show(ids[0]), local.show(ids[0]))
    same(remote.suggest(3), local.suggest(3))
    same(remote.jobs(), local.jobs())
    assert remote.capture("vid0", "cans") == local.capture("vid0", "cans")
    r, l_ = list(remote.crops(proposal_ids=ids)), list(local.crops(proposal_ids=ids))
    assert [c.proposal_id for c in r] == [c.proposal_id for c in l_] == ids
    np.testing.assert_array_equal(r[1].depth, l_[1].depth)
    with pytest.raises(LabelerError, match="unknown class 'banana'"):
        remote.label(ids, "banana", user="ann")
    with pytest.raises(LabelerError, match="unknown class 'banana'"):
        local.label(ids, "banana")


def test_cli_against_a_running_node_over_zenoh(tmp_path):
    """`weaksight labeler label/list --connect EP`: the CLI's commands through RemoteLabeler."""
    from typer.testing import CliRunner

    from services.labeler.cli import app

    ep = f"tcp/127.0.0.1:{free_port()}"
    node_bus = ZenohBus(BusConfig(listen=[ep], multicast_scouting=False, shared_memory=False))
    node = LabelerNode(node_bus, LabelerConfig(store=tmp_path / "s", web=False, features=False))
    thread = node.run_in_thread()

    def cli(*args: str):
        # each command opens a fresh Zenoh session: a query sent before the node's queryables are known
        # to it gets no reply, so ask again (label and list are idempotent)
        for _ in range(50):
            r = CliRunner().invoke(app, [*args, "--connect", ep, "--no-multicast", "--timeout", "5"])
            if "no reply" not in r.output:
                return r
        return r

    try:
        ids = node.core.ingest(fake_proposal_set(0, n=3)[0]).new
        r = cli("label", ids[0], "--class", "cans")
        assert r.exit_code == 0, r.output
        assert node.core.store.get(ids[0]).label == "cans"
        r = cli("list", "--json", "--filter", "labelled")
        assert r.exit_code == 0 and [i["proposal_id"] for i in json.loads(r.stdout)["items"]] == ids[:1]
        r = cli("label", "no/such/id", "--class", "cans")
        assert r.exit_code == 2 and "unknown proposal 'no/such/id'" in r.output
    finally:
        node.stop()
        thread.join(10)
        node_bus.close()


def test_untrusted_announcements_and_forged_labels_are_refused(world):
    """An unsigned or foreign-key model announcement starts no recompute; a 'gp' label or one without an
    annotator is refused at the API; each refusal is counted."""
    from common.signing import ModelSigner

    node, bus, rec = world
    client = RemoteLabeler(bus, timeout=10)
    pset = fake_proposal_set(0, n=3)[0]
    ids = client.api("ingest", pset)["new"]
    assert wait_until(lambda: node.core.features.current_version == "rec-v1", 20)
    base = dict(
        version="rec-v9", arch="lite", classes=list(node.core.classes), sha256="ab" * 32, size_bytes=9
    )
    # three senders: the node's inbox keeps the newest announcement of each publisher, so all three are
    # screened (one sender's burst would be coalesced to its newest, counted)
    senders = [MemoryBus(network=bus.network) for _ in range(3)]
    anns = [
        ModelAnnouncement(**base),
        signed(ModelAnnouncement(**base), ModelSigner.generate()),
        signed(ModelAnnouncement(**base, fetch_key="attacker/weights")),
    ]
    for sender, msg in zip(senders, anns, strict=True):
        sender.publisher(bus.keys.model_announce(), ModelAnnouncement, Delivery.RELIABLE).put(msg)
    assert wait_until(lambda: node.counters.get("models_refused", 0) == 3, 10)
    for sender in senders:
        sender.close()
    assert node._deploy.empty() and node.core.features.current_version == "rec-v1"
    for ev, match in [
        (LabelEvent(proposal_ids=ids, label="cans", source="gp", confidence=1.0, user="m"), "source: 'gp'"),
        (LabelEvent(proposal_ids=ids, label="cans", gp_model_id="gpc-x", user="m"), "gp_model_id"),
        (LabelEvent(proposal_ids=ids, label="cans"), "user: a label must name its annotator"),
    ]:
        with pytest.raises(LabelerError, match=match):
            client.api("label", ev)
    assert all(node.core.store.get(i).label is None for i in ids)
    assert node.counters["bad_requests"] == 3
    client.label(ids[:1], "cans", user="alice")
    assert node.core.store.history(ids[0])[-1]["user"] == "alice"
