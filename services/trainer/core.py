"""The trainer's core: one TrainJob + its crops -> a fine-tuned, validated, registered model. No zenoh here.

Initialisation of a job's net (recorded in the model's metadata and registry record):
  - base_model (a registry version): its streams (and the fusion/heads when the classes are the same).
  - Depth-Net: a `weaksight trainer pretrain` checkpoint (`depth_init = "views"`), else Xavier (`"random"`).
  - RGB-Net: `rgb_init = "imagenet"` from torchvision's VGG16 file (paper arch only), `"synthetic"` from a
    `weaksight trainer pretrain-rgb` checkpoint, or `"random"`. When a synthetic init finds no checkpoint,
    `TrainerCore.run_job` first runs `pretrain_rgb`, an explicit step of its own (logged, stage
    "pretrain-rgb" in the progress), and caches the result in `work_dir` for the next jobs; `init_model`
    itself never trains.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from services.trainer.finetune import (
    WORK_SIDE_FACTOR,
    CropData,
    FinetuneConfig,
    Finetuner,
    ProgressFn,
    TrainError,
    evaluate,
    preset,
    split_validation,
)
from services.trainer.registry import ModelRecord, ModelRegistry

RGB_INITS = ("auto", "imagenet", "synthetic", "random")
log = logging.getLogger("weaksight.trainer")


class JobCancelled(RuntimeError):
    """Raised from the progress hook when the trainer lost its lease or is stopping; the checkpoint stays."""


@dataclass
class TrainerSettings:
    work_dir: Path = Path("runs/trainer/work")
    rgb_init: str = "auto"  # auto | imagenet | synthetic | random
    imagenet_vgg16_path: Path | None = None
    rgb_pretrained: Path | None = None  # checkpoint from `weaksight trainer pretrain-rgb`
    depth_pretrained: Path | None = None  # checkpoint from `weaksight trainer pretrain --views`
    iterations_scale: float = 1.0  # multiply every step's iterations (quick demos, tests)
    # per-step field overrides, e.g. {"depth": {"lr": 0.01}}
    overrides: dict[str, Any] = field(default_factory=dict)
    device: str = "auto"  # auto (cuda when available) | cpu | cuda | cuda:N

    def __post_init__(self) -> None:
        if self.rgb_init not in RGB_INITS:
            raise ValueError(f"rgb_init: {self.rgb_init!r} is not one of {RGB_INITS}")
        if self.iterations_scale <= 0:
            raise ValueError(f"iterations_scale: {self.iterations_scale} must be > 0")


def job_config(job_preset: str, settings: TrainerSettings, seed: int = 0) -> FinetuneConfig:
    cfg = preset(job_preset)
    if settings.iterations_scale != 1.0:
        cfg = cfg.scaled(settings.iterations_scale)
    steps = []
    for s in cfg.steps:
        ov = settings.overrides.get(s.name, {})
        unknown = set(ov) - {"batch_size", "lr", "weight_decay", "iterations", "momentum"}
        if unknown:
            raise ValueError(f"overrides.{s.name}: unknown field(s) {sorted(unknown)}")
        steps.append(replace(s, **ov))
    return replace(cfg, steps=tuple(steps), seed=seed)


def _load_streams(model: nn.Module, state: dict[str, torch.Tensor], prefixes: tuple[str, ...]) -> list[str]:
    ours = model.state_dict()
    taken = {}
    for k, v in state.items():
        if (
            k.startswith(prefixes)
            and k in ours
            and ours[k].shape == v.shape
            and not k.startswith("depth.fc8")
        ):
            taken[k] = v
    model.load_state_dict(taken, strict=False)
    return sorted(taken)


def init_model(
    arch: str,
    classes: list[str],
    settings: TrainerSettings,
    registry: ModelRegistry | None = None,
    base_model: str | None = None,
    seed: int = 0,
) -> tuple[nn.Module, dict[str, Any]]:
    """A two-stream net for a job, initialised as the module docstring says; returns (model, init meta)."""
    from common.model.checkpoint import import_torchvision_vgg16, load_checkpoint
    from common.model.nets import build_model

    torch.manual_seed(seed)
    model = build_model(arch, list(classes))
    info: dict[str, Any] = {"rgb_init": "random", "depth_init": "random", "base_model": None}
    if base_model:
        if registry is None:
            raise TrainError(f"base_model: {base_model!r} given but there is no registry")
        base, meta = load_checkpoint(registry.path(base_model))
        if base.arch != arch:
            raise TrainError(f"base_model {base_model}: arch {base.arch!r} differs from the job's {arch!r}")
        prefixes = ("rgb.", "depth.") + (
            ("rgb_head.", "depth_head.", "fusion.") if base.classes == list(classes) else ()
        )
        _load_streams(model, base.state_dict(), prefixes)
        info.update(
            rgb_init=meta.get("rgb_init", ""),
            depth_init=meta.get("depth_init", ""),
            base_model=registry.resolve(base_model),
        )
        return model, info
    if settings.depth_pretrained:
        dm, _ = load_checkpoint(settings.depth_pretrained)
        if dm.arch != arch:
            raise TrainError(f"depth_pretrained: arch {dm.arch!r} differs from the job's {arch!r}")
        _load_streams(model, dm.state_dict(), ("depth.",))
        info["depth_init"] = "views"
    mode = rgb_source(arch, settings)
    if mode == "imagenet":
        import_torchvision_vgg16(model, settings.imagenet_vgg16_path)
        info["rgb_init"] = "imagenet"
    elif mode == "synthetic":
        path = synthetic_rgb_checkpoint(arch, settings)
        if not path.exists():
            raise TrainError(
                f"rgb_init: no RGB-Net checkpoint at {path}; run `weaksight trainer pretrain-rgb` "
                "(or `pretrain_rgb`) first"
            )
        rm, _ = load_checkpoint(path)
        _load_streams(model, rm.state_dict(), ("rgb.",))
        info["rgb_init"] = "synthetic"
    return model, info


def rgb_source(arch: str, settings: TrainerSettings) -> str:
    """Where a new net's RGB stream comes from: imagenet | synthetic | random (raises for an impossible
    'imagenet')."""
    mode = settings.rgb_init
    if mode in ("auto", "imagenet") and settings.imagenet_vgg16_path and arch == "paper":
        return "imagenet"
    if mode == "imagenet":
        raise TrainError(
            "rgb_init: 'imagenet' needs imagenet_vgg16_path (torchvision's vgg16 file) and arch 'paper'"
        )
    return "synthetic" if mode in ("auto", "synthetic") else "random"


def synthetic_rgb_checkpoint(arch: str, settings: TrainerSettings) -> Path:
    """The RGB-Net checkpoint a synthetic init loads: `rgb_pretrained` when it exists, else the cache in
    `work_dir` that `pretrain_rgb` writes (once per machine and arch)."""
    if settings.rgb_pretrained is not None and Path(settings.rgb_pretrained).exists():
        return Path(settings.rgb_pretrained)
    return Path(settings.work_dir) / f"rgb_synthetic_{arch}.pt"


def pretrain_rgb(arch: str, settings: TrainerSettings, progress: ProgressFn | None = None) -> Path:
    """Pretrain the RGB-Net on procedural renders into the `work_dir` cache (what `weaksight trainer
    pretrain-rgb` does ahead of time); returns the checkpoint."""
    from common.model.checkpoint import save_checkpoint
    from common.model.nets import build_model
    from services.trainer.pretrain import pretrain_rgb_synthetic

    path = synthetic_rgb_checkpoint(arch, settings)
    log.warning(
        "rgb_init=%s: no ImageNet weights and no RGB-Net checkpoint for arch %s: pretraining one on procedural "
        "renders first, cached at %s for later jobs (`weaksight trainer pretrain-rgb` does this ahead of time)",
        settings.rgb_init,
        arch,
        path,
    )
    t0 = time.perf_counter()
    tmp = build_model(arch, ["synthetic"])
    m = pretrain_rgb_synthetic(tmp, progress=progress)
    save_checkpoint(tmp, path, {"kind": "rgb-pretrain", "rgb_init": "synthetic", **m})
    log.info("RGB-Net pretrained in %.0f s: %s", time.perf_counter() - t0, path)
    return path


@dataclass
class JobResult:
    record: ModelRecord
    model_path: Path
    metrics: dict[str, float]
    seconds: float
    resumed_from: tuple[str, int] | None


class TrainerCore:
    def __init__(self, registry: ModelRegistry, settings: TrainerSettings | None = None):
        self.registry = registry
        self.settings = settings or TrainerSettings()

    def job_dir(self, job_id: str) -> Path:
        d = Path(self.settings.work_dir) / job_id
        d.mkdir(parents=True, exist_ok=True)
        return d

    def run_job(
        self,
        job: Any,
        crops: dict[str, tuple[np.ndarray, np.ndarray, float]],
        progress: ProgressFn | None = None,
        should_stop: Callable[[], bool] | None = None,
        seed: int = 0,
    ) -> JobResult:
        """Fine-tune on the job's samples, validate, save and register. Resumes from the job's checkpoint."""
        from common.model.checkpoint import save_checkpoint

        t0 = time.perf_counter()
        cfg = job_config(job.preset, self.settings, seed)
        data = CropData.from_samples(job.samples, crops, job.classes, job.eta)
        train_idx, val_idx = split_validation(data, cfg)
        if (
            not job.base_model
            and rgb_source(job.arch, self.settings) == "synthetic"
            and not synthetic_rgb_checkpoint(job.arch, self.settings).exists()
        ):
            pretrain_rgb(job.arch, self.settings, progress)
        model, info = init_model(job.arch, job.classes, self.settings, self.registry, job.base_model, seed)
        data = data.shrunk(WORK_SIDE_FACTOR * model.input_size)

        def hook(stage: str, it: int, total: int, loss: float) -> None:
            if should_stop is not None and should_stop():
                raise JobCancelled(f"job {job.job_id}: stopped at {stage} {it}/{total}")
            if progress is not None:
                progress(stage, it, total, loss)

        dev = torch.device(
            ("cuda" if torch.cuda.is_available() else "cpu")
            if self.settings.device == "auto"
            else self.settings.device
        )
        model.to(dev)
        jd = self.job_dir(job.job_id)
        tuner = Finetuner(
            model, data.subset(train_idx), cfg, jd / "finetune.pt", run_id=job.job_id, progress=hook
        )
        res = tuner.run()
        metrics = {f"val_{k}": v for k, v in evaluate(model, data.subset(val_idx)).items()}
        metrics.update({f"train_{k}": v for k, v in evaluate(model, data.subset(train_idx)).items()})
        for name, ls in res.losses.items():
            if ls:
                metrics[f"loss_{name}_last"] = float(np.mean(ls[-10:]))
        counts = {s: sum(1 for x in data.sources if x == s) for s in ("manual", "gp", "import")}
        metrics.update({f"n_{k}": float(v) for k, v in counts.items()})
        metrics["n_val"] = float(len(val_idx))
        meta = {
            "kind": "finetune",
            "job_id": job.job_id,
            "snapshot_id": job.snapshot_id,
            "preset": job.preset,
            "eta": job.eta,
            "config": cfg.fingerprint(),
            "metrics": metrics,
            **info,
        }
        model_path = jd / "model.pt"
        for (
            earlier
        ) in self.registry.list():  # killed after registering, before completing: do not register twice
            if earlier.job_id == job.job_id and earlier.extra.get("config") == cfg.fingerprint():
                return JobResult(
                    earlier,
                    self.registry.path(earlier.version),
                    earlier.metrics,
                    time.perf_counter() - t0,
                    res.resumed_from,
                )
        save_checkpoint(model, model_path, meta)
        rec = self.registry.register(
            model_path,
            ModelRecord(
                version="",
                arch=job.arch,
                classes=list(job.classes),
                job_id=job.job_id,
                snapshot_id=job.snapshot_id,
                parent=info.get("base_model"),
                metrics=metrics,
                rgb_init=info["rgb_init"],
                extra={
                    "depth_init": info["depth_init"],
                    "preset": job.preset,
                    "eta": job.eta,
                    "config": cfg.fingerprint(),
                },
            ),
        )
        return JobResult(rec, model_path, metrics, time.perf_counter() - t0, res.resumed_from)


# --------------------------------------------------------------------------------------------------------
# job bundles: a job and its crops in a folder (offline fine-tuning, torchrun, the benchmark)

BUNDLE_JOB = "job.json"
BUNDLE_CROPS = "crops.npz"


def save_bundle(folder: str | Path, job: Any, crops: dict[str, tuple[np.ndarray, np.ndarray, float]]) -> Path:
    """Write `job.json` (the TrainJob) and `crops.npz` (ids, rgb, depth, depth_scale per proposal)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / BUNDLE_JOB).write_text(job.model_dump_json(indent=1))
    ids = list(crops)
    arrays: dict[str, np.ndarray] = {"ids": np.asarray(ids), "scales": np.asarray([crops[i][2] for i in ids])}
    for n, i in enumerate(ids):
        arrays[f"rgb_{n}"], arrays[f"depth_{n}"] = crops[i][0], crops[i][1]
    np.savez(folder / BUNDLE_CROPS, **arrays)
    return folder


def load_bundle(folder: str | Path) -> tuple[Any, dict[str, tuple[np.ndarray, np.ndarray, float]]]:
    from common.messages import TrainJob

    folder = Path(folder)
    for name in (BUNDLE_JOB, BUNDLE_CROPS):
        if not (folder / name).exists():
            raise ValueError(f"bundle: {folder} has no {name}")
    job = TrainJob.model_validate_json((folder / BUNDLE_JOB).read_text())
    z = np.load(folder / BUNDLE_CROPS)
    ids, scales = [str(x) for x in z["ids"]], z["scales"]
    return job, {i: (z[f"rgb_{n}"], z[f"depth_{n}"], float(scales[n])) for n, i in enumerate(ids)}
