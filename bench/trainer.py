"""`weaksight bench trainer`: training throughput of the paper and lite nets per step, and the CPU preset
end to end on a small synthetic job (fine-tuning + validation + registration)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.trainer.finetune import CropData, FinetuneConfig, Finetuner, StepConfig, preset
from services.trainer.synthetic import make_synthetic_job

CLASSES = ["c0", "c1", "c2", "c3", "c4"]


def _throughput(
    arch: str, step: str, batch: int, iters: int, device: torch.device, crop_side: int
) -> dict[str, Any]:
    from common.model.nets import build_model

    job, crops = make_synthetic_job(CLASSES, per_class=max(2, batch // len(CLASSES) + 1), side=crop_side)
    data = CropData.from_samples(job.samples, crops, job.classes, job.eta)
    torch.manual_seed(0)
    model = build_model(arch, CLASSES).to(device)
    warm = FinetuneConfig(steps=(StepConfig(step, batch, 1e-3, 5e-4, 1),), bn_recalibration_batches=0)
    Finetuner(model, data, warm).run()  # first iteration allocates; not timed
    cfg = FinetuneConfig(steps=(StepConfig(step, batch, 1e-3, 5e-4, iters),), bn_recalibration_batches=0)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    res = Finetuner(model, data, cfg).run()
    if device.type == "cuda":
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    return {
        "arch": arch,
        "step": step,
        "device": str(device),
        "batch": batch,
        "iterations": iters,
        "samples_per_s": round(res.samples_seen / dt, 2),
        "s_per_iteration": round(dt / iters, 3),
    }


def run_trainer_bench(quick: bool = False, paper: bool = True) -> dict[str, Any]:
    """Samples/s (SGD step incl. preprocessing and augmentation) for each net and step; CPU preset end to end."""
    from services.trainer.core import TrainerCore, TrainerSettings
    from services.trainer.registry import ModelRegistry

    rows: list[dict[str, Any]] = []
    cpu = torch.device("cpu")
    for step in ("depth", "both", "fusion"):
        rows.append(_throughput("lite", step, 16, 5 if quick else 20, cpu, 64))
    if paper:
        for step in ("both",) if quick else ("depth", "both", "fusion"):
            rows.append(_throughput("paper", step, 2, 1 if quick else 2, cpu, 224))
    if torch.cuda.is_available():
        gpu = torch.device("cuda")
        for arch, batch, side in (("lite", 64, 64), ("paper", 32, 224)):
            for step in ("depth", "both", "fusion"):
                rows.append(_throughput(arch, step, batch, 5 if quick else 20, gpu, side))

    # the CPU preset end to end: a synthetic job of 5 classes x 24 proposals (half GP-labelled), lite nets
    job, crops = make_synthetic_job(CLASSES, per_class=24, side=64, preset="cpu")
    scale = 0.25 if quick else 1.0
    with tempfile.TemporaryDirectory() as tmp:
        core = TrainerCore(
            ModelRegistry(Path(tmp) / "reg"),
            TrainerSettings(
                work_dir=Path(tmp) / "work", rgb_init="random", iterations_scale=scale, device="cpu"
            ),
        )
        t0 = time.perf_counter()
        res = core.run_job(job, crops)
        e2e = time.perf_counter() - t0
    cfg = preset("cpu")
    return {
        "rows": rows,
        "cpu_preset": {
            "seconds_end_to_end": round(e2e, 1),
            "iterations": [round(s.iterations * scale) for s in cfg.steps],
            "batch": [s.batch_size for s in cfg.steps],
            "samples": len(job.samples),
            "val_acc": round(res.metrics.get("val_acc", float("nan")), 3),
            "train_acc": round(res.metrics.get("train_acc", float("nan")), 3),
            "iterations_scale": scale,
        },
        "torch_threads": torch.get_num_threads(),
        "note": "CPU figures on a shared 2-core machine are under contention; rerun on a quiet machine",
        "n_params": _param_counts(),
    }


def _param_counts() -> dict[str, float]:
    from common.model.nets import build_model

    out = {}
    for arch in ("lite", "paper"):
        with torch.device("meta"):
            m = build_model(arch, CLASSES, init_weights=False)
        out[f"{arch}_params_M"] = round(sum(p.numel() for p in m.parameters()) / 1e6, 2)
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run_trainer_bench(quick=True, paper=False), indent=1, default=float))
    np.seterr(all="ignore")
