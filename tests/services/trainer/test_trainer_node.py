"""Trainer node: claims with a lease, a lost lease hands the job to another trainer, a job ends registered
and announced, progress goes out on the bus, and a killed trainer resumes from its checkpoint."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch
from fixtures.labeler import labeler_with_synthetic_job, serve_labeler

from common.bus import MemoryBus, MemoryNetwork
from common.messages import ModelAnnouncement, TrainProgress
from common.protocols.base import Refused
from common.protocols.jobs import JobQueueClient
from common.signing import ModelTrust
from services.trainer.core import TrainerCore, TrainerSettings
from services.trainer.node import TrainerConfig, TrainerNode
from services.trainer.registry import ModelRegistry
from services.trainer.synthetic import make_synthetic_job

torch.set_num_threads(1)
CLASSES = ["a", "b", "c"]


@pytest.fixture
def world(tmp_path: Path):
    """The labeler's real request handlers (store, queue, crop pages) on an in-memory network, one job queued."""
    net = MemoryNetwork()
    labeler_bus = MemoryBus(network=net)
    lab, job, crops = labeler_with_synthetic_job(tmp_path / "labeler", CLASSES)
    stop = serve_labeler(labeler_bus, lab)
    yield net, lab, job, crops
    stop()
    labeler_bus.close()
    lab.close()


def node_config(tmp_path: Path, name: str, **kw) -> TrainerConfig:
    base = dict(
        instance=name,
        registry_dir=tmp_path / f"{name}-registry",
        work_dir=tmp_path / f"{name}-work",
        lease_s=30.0,
        heartbeat_s=0.2,
        poll_s=0.05,
        rgb_init="random",
        iterations_scale=0.05,  # cpu preset x 0.05: a few iterations per step
        progress_bar=False,
        progress_interval_s=0.01,
    )
    base.update(kw)
    return TrainerConfig(**base)


def test_lease_expiry_hands_the_job_to_another_trainer(world, tmp_path: Path):
    net, lab, job, _ = world
    now = [1000.0]
    lab.queue.clock = lambda: now[0]  # leases run out when the test says so, not after a sleep
    a = JobQueueClient(MemoryBus(network=net), "trainer-a")
    got = a.claim(lease_s=0.3)
    assert got is not None and got.job_id == job.job_id and got.claimed_by == "trainer-a"
    assert [s.proposal_id for s in got.samples] == [s.proposal_id for s in job.samples]
    b = JobQueueClient(MemoryBus(network=net), "trainer-b")
    assert b.claim(lease_s=0.3) is None  # leased: nobody else gets it
    now[0] += 0.45  # trainer-a "died": no heartbeat
    again = b.claim(lease_s=30)
    assert again is not None and again.job_id == job.job_id and again.claimed_by == "trainer-b"
    with pytest.raises(Refused, match="not 'trainer-a'"):  # a lost the job, and is told so
        a.heartbeat(job.job_id, 30)
    renewed = b.heartbeat(job.job_id, 30)
    assert renewed.lease_until == now[0] + 30 and renewed.samples == []  # heartbeats stay small


def test_node_trains_registers_announces_and_completes(world, tmp_path: Path):
    net, lab, job, _ = world
    bus = MemoryBus(network=net)
    watcher = MemoryBus(network=net)
    anns = watcher.subscribe(watcher.keys.model_announce(), ModelAnnouncement)
    progress = watcher.subscribe(watcher.keys.train_progress("*"), TrainProgress, depth=10_000)
    node = TrainerNode(bus, node_config(tmp_path, "t1"))
    t = node.run_in_thread()
    try:
        ann = anns.recv(120)
        assert ann is not None, node.last_error
        assert ann.action == "deploy" and ann.job_id == job.job_id and ann.classes == CLASSES
        assert ann.fetch_key == bus.keys.model_fetch(ann.version) and ann.rgb_init == "random"
        # signed by the registry's key (made at start under registry_dir), the .pub being what consumers trust
        pub = (tmp_path / "t1-registry" / "signing.pub").read_text().strip()
        assert ModelTrust(trusted_keys=[pub]).verifier(bus.keys.prefix).check_announcement(ann, "") == pub
        deadline = time.time() + 10
        while lab.queue.get(job.job_id).state != "done" and time.time() < deadline:
            time.sleep(0.05)
        done = lab.queue.get(job.job_id)
        assert done.state == "done" and done.result_model == ann.version
        rec = node.registry.show(ann.version)
        assert rec.job_id == job.job_id and rec.snapshot_id == job.snapshot_id and "val_acc" in rec.metrics
        assert node.registry.deployed() == ann.version and node.registry.verify(ann.version)
        stages = set()
        while (p := progress.recv(0.1)) is not None:
            stages.add(p.stage)
        assert {"fetch", "depth", "both", "fusion", "done"} <= stages
    finally:
        node.stop()
        t.join(10)
        bus.close()
        watcher.close()


def test_killed_trainer_resumes_the_same_job_from_its_checkpoint(tmp_path: Path):
    job, crops = make_synthetic_job(CLASSES, per_class=6, side=24, preset="cpu")
    settings = TrainerSettings(work_dir=tmp_path / "work", rgb_init="random", iterations_scale=0.1)

    class Killed(Exception):
        pass

    def die(stage, it, total, loss):
        if stage == "both" and it == 5:
            raise Killed  # stands in for SIGKILL (tests/services/trainer/test_trainer_finetune.py does a real one)

    first = TrainerCore(ModelRegistry(tmp_path / "reg"), settings)
    with pytest.raises(Killed):
        first.run_job(job, crops, progress=die)
    assert (tmp_path / "work" / job.job_id / "finetune.pt").exists()
    res = TrainerCore(ModelRegistry(tmp_path / "reg"), settings).run_job(job, crops)
    assert res.resumed_from is not None and res.resumed_from[0] == "both"
    # killed after registering but before the queue heard "complete": a rerun does not register twice
    again = TrainerCore(ModelRegistry(tmp_path / "reg"), settings).run_job(job, crops)
    assert again.record.version == res.record.version and len(ModelRegistry(tmp_path / "reg").list()) == 1
    # the same job without interruption gives the same weights
    ref = TrainerCore(
        ModelRegistry(tmp_path / "reg2"),
        TrainerSettings(work_dir=tmp_path / "work2", rgb_init="random", iterations_scale=0.1),
    ).run_job(job, crops)
    from common.model.checkpoint import load_checkpoint

    a, _ = load_checkpoint(res.model_path)
    b, _ = load_checkpoint(ref.model_path)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_initialisation_from_rgb_pretraining_depth_pretraining_and_a_base_model(tmp_path: Path):
    from common.model.checkpoint import save_checkpoint
    from common.model.nets import build_model
    from services.trainer.core import init_model

    torch.manual_seed(1)
    rgb_src = build_model("lite", ["synthetic"])
    save_checkpoint(rgb_src, tmp_path / "rgb.pt", {"rgb_init": "synthetic"})
    depth_src = build_model("lite", ["v1", "v2"], depth_pretrain_classes=2)
    save_checkpoint(depth_src, tmp_path / "depth.pt", {"depth_init": "views"})
    settings = TrainerSettings(
        work_dir=tmp_path / "w",
        rgb_init="synthetic",
        rgb_pretrained=tmp_path / "rgb.pt",
        depth_pretrained=tmp_path / "depth.pt",
    )
    m, info = init_model("lite", CLASSES, settings)
    assert info["rgb_init"] == "synthetic" and info["depth_init"] == "views"
    for k, v in rgb_src.rgb.state_dict().items():
        assert torch.equal(m.rgb.state_dict()[k], v), k
    for k, v in depth_src.depth.state_dict().items():
        if not k.startswith("fc8"):  # the pretraining head (view classes) is not carried over
            assert torch.equal(m.depth.state_dict()[k], v), k

    # a job with base_model starts from that version and records it as the parent
    reg = ModelRegistry(tmp_path / "reg")
    save_checkpoint(m, tmp_path / "m.pt", {"rgb_init": "synthetic", "depth_init": "views"})
    from services.trainer.registry import ModelRecord

    v = reg.register(tmp_path / "m.pt", ModelRecord(version="", arch="lite", classes=CLASSES)).version
    m2, info2 = init_model(
        "lite", CLASSES, TrainerSettings(work_dir=tmp_path / "w", rgb_init="random"), reg, v
    )
    assert info2["base_model"] == v and info2["rgb_init"] == "synthetic"
    for k, val in m.state_dict().items():
        assert torch.equal(m2.state_dict()[k], val), k
    with pytest.raises(ValueError, match="imagenet"):
        init_model("lite", CLASSES, TrainerSettings(work_dir=tmp_path / "w", rgb_init="imagenet"))


def test_with_the_real_labeler_node(tmp_path: Path):
    """Labeler node (store, queue, crops API) + trainer node on one in-memory network, no shared folders."""
    labeler_node = pytest.importorskip("services.labeler.node")
    from common.messages import Ack, LabelEvent
    from synth.proposals import fake_proposal_set

    net = MemoryNetwork()
    lab_cfg = labeler_node.LabelerConfig(
        instance="lab",
        store=tmp_path / "store",
        features=False,
        web=False,
        durability="normal",
        preset="cpu",
        # the trainer's registry makes its key at start; the labeler reads the .pub when a result comes
        model_trust={"trusted_keys": [str(tmp_path / "t-real-registry" / "signing.pub")]},
    )
    lab = labeler_node.LabelerNode(MemoryBus(network=net), lab_cfg)
    lt = lab.run_in_thread()
    client = MemoryBus(network=net)
    watcher = MemoryBus(network=net)
    anns = watcher.subscribe(watcher.keys.model_announce(), ModelAnnouncement)
    trainer = TrainerNode(MemoryBus(network=net), node_config(tmp_path, "t-real", iterations_scale=0.03))
    tt = None
    try:
        truth: dict[str, str] = {}
        for seq in range(6):
            pset, cats = fake_proposal_set(seq, n=5, classes=("bottles", "cans", "chains"))
            ack = client.request_one(client.keys.labeler_api("ingest"), pset, Ack, 10)
            assert ack.ok, ack.detail
            truth.update({p.proposal_id: c for p, c in zip(pset.proposals, cats, strict=True)})
        for pid, c in truth.items():
            ack = client.request_one(
                client.keys.labeler_api("label"),
                LabelEvent(proposal_ids=[pid], label=c, user="test"),
                Ack,
                10,
            )
            assert ack.ok, ack.detail
        ack = client.request_one(client.keys.labeler_api("enqueue"), None, Ack, 10)
        assert ack.ok, ack.detail
        job_id = ack.data["job"]["job_id"]
        tt = trainer.run_in_thread()
        ann = anns.recv(180)
        assert ann is not None, trainer.last_error
        assert ann.job_id == job_id
        deadline = time.time() + 10
        while lab.core.queue.get(job_id).state != "done" and time.time() < deadline:
            time.sleep(0.05)
        assert lab.core.queue.get(job_id).state == "done"
        assert lab.core.queue.get(job_id).result_model == ann.version
    finally:
        trainer.stop()
        if tt is not None:
            tt.join(10)
        lab.stop()
        lt.join(10)
        for b in (client, watcher):
            b.close()


def test_a_trainer_that_lost_its_lease_drops_the_job(world, tmp_path: Path):
    net, lab, job, _ = world
    watcher = MemoryBus(network=net)
    progress = watcher.subscribe(watcher.keys.train_progress("*"), TrainProgress, depth=10_000)
    anns = watcher.subscribe(watcher.keys.model_announce(), ModelAnnouncement)
    node = TrainerNode(
        MemoryBus(network=net), node_config(tmp_path, "slow", iterations_scale=1.0, heartbeat_s=0.1)
    )
    t = node.run_in_thread()
    try:
        deadline = time.time() + 60
        while (p := progress.recv(1.0)) is None or p.stage != "depth":
            assert time.time() < deadline, node.last_error
        with lab.store.write() as db:  # the lease "expired" and another trainer took the job
            db.execute("UPDATE train_jobs SET claimed_by='someone-else' WHERE job_id=?", (job.job_id,))
        deadline = time.time() + 30
        while node.current_job is not None and time.time() < deadline:
            time.sleep(0.05)
        assert node.current_job is None and node.lost_lease.is_set()
        assert anns.recv(0.5) is None and lab.queue.get(job.job_id).state == "claimed"
        assert (tmp_path / "slow-work" / job.job_id).exists()  # its checkpoint stays for a later resume
    finally:
        node.stop()
        t.join(10)
        watcher.close()


def test_the_registry_host_announces_its_deployed_model_when_it_starts(tmp_path: Path):
    """A recognizer that started before the registry (its 'deployed' fetch unanswered) learns it from this."""
    from fixtures.net import wait_until

    cfg = node_config(tmp_path, "t-start")
    registry = ModelRegistry(cfg.registry_dir)
    model = tmp_path / "m.pt"
    model.write_bytes(b"weights")
    rec = registry.register(model, {"version": "", "arch": "lite", "classes": CLASSES})
    registry.promote(rec.version)
    net = MemoryNetwork()
    watcher = MemoryBus(network=net)
    anns = watcher.subscribe(watcher.keys.model_announce(), ModelAnnouncement)
    node = TrainerNode(MemoryBus(network=net), cfg)
    t = node.run_in_thread()
    try:
        ann = wait_until(lambda: anns.recv(0.2), 30, what="an announcement")
        assert ann.action == "deploy" and ann.version == rec.version and ann.job_id is None
        assert ann.fetch_key == watcher.keys.model_fetch(rec.version) and ann.sha256 == rec.sha256
    finally:
        node.stop()
        t.join(10)
        watcher.close()
