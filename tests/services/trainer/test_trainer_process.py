"""The trainer as a real process over Zenoh: SIGKILL mid-job, restart, it resumes the same job and ends with
the weights of an uninterrupted run; the model is then fetched from its registry over Zenoh."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from fixtures.net import free_port, wait_until

from common.bus import BusConfig, ZenohBus
from common.messages import ModelAnnouncement, TrainProgress
from common.protocols.registry import RegistryClient
from services.trainer.core import TrainerCore, TrainerSettings
from services.trainer.registry import ModelRegistry

torch.set_num_threads(1)
CLASSES = ["a", "b", "c"]
SCALE = 0.1  # cpu preset x 0.1: 12 / 8 / 4 iterations


def _trainer(tmp: Path, ep: str) -> subprocess.Popen:
    sets = {
        "registry_dir": tmp / "registry",
        "work_dir": tmp / "work",
        "lease_s": 2.0,
        "heartbeat_s": 0.3,
        "poll_s": 0.2,
        "rgb_init": "random",
        "iterations_scale": SCALE,
        "torch_threads": 1,
        "progress_bar": "false",
        "progress_interval_s": 0.01,
        "device": "cpu",
    }
    cmd = [
        sys.executable,
        "-m",
        "services.trainer.cli",
        "run",
        "--connect",
        ep,
        "--no-multicast",
        "--instance",
        "tp",
    ]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


@pytest.mark.slow
def test_sigkill_and_restart_resumes_the_job_over_zenoh(tmp_path: Path):
    from fixtures.labeler import labeler_with_synthetic_job, serve_labeler

    lab, job, crops = labeler_with_synthetic_job(tmp_path / "labeler", CLASSES)
    queue = lab.queue
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = ZenohBus(BusConfig(listen=[ep], multicast_scouting=False))
    stop_labeler = serve_labeler(bus, lab)  # the labeler's real handlers, answering over Zenoh
    progress = bus.subscribe(bus.keys.train_progress("*"), TrainProgress, depth=100_000)
    anns = bus.subscribe(bus.keys.model_announce(), ModelAnnouncement)
    procs: list[subprocess.Popen] = []
    try:
        procs.append(_trainer(tmp_path, ep))
        deadline = time.time() + 120
        while True:  # kill it during step 2
            p = progress.recv(1.0)
            assert time.time() < deadline and procs[0].poll() is None, procs[0].stderr.read().decode()[-2000:]
            if p is not None and p.stage == "both" and p.step >= 3:
                break
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(10)
        assert (tmp_path / "work" / job.job_id / "finetune.pt").exists()
        time.sleep(0.5)
        while progress.recv(0.05) is not None:  # drain what the killed trainer said
            pass
        procs.append(_trainer(tmp_path, ep))  # claims again once the lease (2 s) has run out
        ann = anns.recv(180)
        assert ann is not None, procs[1].stderr.read().decode()[-2000:]
        assert ann.job_id == job.job_id
        stages = set()
        while (p := progress.recv(1.0)) is not None:
            stages.add(p.stage)
        assert "depth" not in stages and {"both", "fusion", "done"} <= stages  # resumed, step 1 not redone
        wait_until(lambda: queue.get(job.job_id).state == "done", 10, what="the job done")
        assert queue.get(job.job_id).result_model == ann.version
        # fetched across processes over Zenoh, byte for byte what the registry holds
        got = RegistryClient(bus, timeout=10).fetch_file(ann.fetch_key, tmp_path / "fetched.pt")
        assert got.sha256 == ann.sha256
        assert (tmp_path / "fetched.pt").read_bytes() == (
            tmp_path / "registry" / "models" / ann.version / "model.pt"
        ).read_bytes()
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
        stop_labeler()
        bus.close()
        lab.close()

    # the same job uninterrupted, in this process: identical weights
    from common.model.checkpoint import load_checkpoint

    ref = TrainerCore(
        ModelRegistry(tmp_path / "ref-reg"),
        TrainerSettings(
            work_dir=tmp_path / "ref-work", rgb_init="random", iterations_scale=SCALE, device="cpu"
        ),
    ).run_job(job, crops)
    a, _ = load_checkpoint(tmp_path / "fetched.pt")
    b, _ = load_checkpoint(ref.model_path)
    for k, v in b.state_dict().items():
        assert torch.equal(a.state_dict()[k], v), k
