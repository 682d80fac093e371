"""Two-process DDP fine-tuning with the gloo backend on CPU, launched by torchrun (torch.distributed.run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from fixtures.net import free_port
from fixtures.paths import REPO_ROOT

from services.trainer.core import load_bundle, save_bundle
from services.trainer.synthetic import make_synthetic_job


def test_bundle_round_trip(tmp_path: Path):
    job, crops = make_synthetic_job(["a", "b"], per_class=2, side=16)
    job2, crops2 = load_bundle(save_bundle(tmp_path / "b", job, crops))
    assert job2 == job and set(crops2) == set(crops)
    k = next(iter(crops))
    assert np.array_equal(crops2[k][0], crops[k][0]) and np.array_equal(crops2[k][1], crops[k][1])


def test_two_process_gloo_ddp_trains(tmp_path: Path):
    job, crops = make_synthetic_job(["a", "b", "c"], per_class=8, side=24, preset="cpu")
    bundle = save_bundle(tmp_path / "job", job, crops)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes=1",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={free_port()}",
        "-m",
        "services.trainer.ddp",
        "--bundle",
        str(bundle),
        "--out",
        str(out),
        "--backend",
        "gloo",
        "--iterations-scale",
        "0.1",
    ]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    p = subprocess.run(cmd, env=env, capture_output=True, timeout=300, cwd=REPO_ROOT)
    assert p.returncode == 0, p.stderr.decode()[-3000:]
    r0 = json.loads((out / "rank0.json").read_text())
    r1 = json.loads((out / "rank1.json").read_text())
    assert r0["world"] == 2 and r1["world"] == 2
    assert r0["digest"] == r1["digest"]  # DDP kept both replicas identical
    depth = r0["losses"]["depth"]
    assert len(depth) == 12 and np.mean(depth[-3:]) < np.mean(depth[:3])
    assert (out / "model.pt").exists() and (out / "finetune.pt").exists()
