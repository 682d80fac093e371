"""Weakly-supervised fine-tuning of the two-stream net: the paper's three steps and its weighted loss.

Loss (the paper's weakly-supervised softmax loss), mean-normalised over the mini-batch::

    loss = ( sum_{i in manual} -log p(y_i | x_i)  +  eta * sum_{j in GP} -log p(y_j | x_j) ) / B

with B the mini-batch size (manual, import and GP samples together). Dividing by B rather than by the sum of
weights keeps eta's meaning exactly the paper's (a GP sample counts eta times a manual one, whatever the batch
mix) and keeps the learning rate independent of the batch size. `import` labels count as manual (weight 1).

Steps (paper, Washington RGB-D experiment):
  1. ``depth``  Depth-Net + its own fc8 (``depth_head``); RGB-Net and the fusion layer frozen.
  2. ``both``   RGB-Net and Depth-Net, each with its own fc8 (sum of the two streams' losses); fusion frozen.
  3. ``fusion`` the fusion fc8 on [fc7_RGB, fc7_D] only; both streams frozen (eval mode: no dropout).

Frozen modules are kept in eval mode and out of the optimiser, so neither their parameters nor their buffers
change. Batches and augmentation are drawn from generators seeded by (seed, step, iteration) and torch's RNG
(dropout) is re-seeded the same way every iteration, so a run resumed from a checkpoint retraces the
uninterrupted run exactly.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.trainer.augment import AugmentConfig, augment_crops

STEP_NAMES = ("depth", "both", "fusion")
SOURCE_WEIGHT_MANUAL = 1.0  # manual and import labels; GP-labelled ones weigh eta
CANONICAL_DEPTH_SCALE = 0.001  # crops of a job are brought to millimetres so one batch has one scale


class TrainError(ValueError):
    """A training job that cannot run (bad data, bad config); the text says which field and value."""


@dataclass(frozen=True)
class StepConfig:
    name: str
    batch_size: int
    lr: float
    weight_decay: float
    iterations: int
    momentum: float = 0.9  # the paper's SGD momentum (ModelNet pretraining)

    def __post_init__(self) -> None:
        if self.name not in STEP_NAMES:
            raise ValueError(f"step.name: {self.name!r} is not one of {STEP_NAMES}")
        if self.batch_size < 1:
            raise ValueError(f"step {self.name}.batch_size: {self.batch_size} must be >= 1")
        if self.lr <= 0:
            raise ValueError(f"step {self.name}.lr: {self.lr} must be > 0")
        if self.weight_decay < 0:
            raise ValueError(f"step {self.name}.weight_decay: {self.weight_decay} must be >= 0")
        if self.iterations < 0:
            raise ValueError(f"step {self.name}.iterations: {self.iterations} must be >= 0")


@dataclass(frozen=True)
class FinetuneConfig:
    steps: tuple[StepConfig, ...]
    seed: int = 0
    checkpoint_every: int = 25  # iterations between resumable checkpoints
    val_fraction: float = 0.15  # of the manual labels per class, held out for validation metrics
    min_val_per_class: int = 3  # classes with fewer manual labels keep them all for training
    bn_recalibration_batches: int = 50  # after each step, see recalibrate_batchnorm (lite nets have BN)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction: {self.val_fraction} is not in [0, 1)")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: {self.checkpoint_every} must be >= 1")

    def fingerprint(self) -> str:
        """Hash of everything that shapes the trajectory: a checkpoint only resumes a run with the same one."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]

    def scaled(self, iterations_factor: float) -> FinetuneConfig:
        return replace(
            self,
            steps=tuple(
                replace(s, iterations=max(1, round(s.iterations * iterations_factor))) for s in self.steps
            ),
        )


# Paper values (GPU preset): batch 64/32/32, lr 1e-2/1e-3/5e-4, weight decay 5e-4, 20K/10K/5K iterations.
PAPER_WEIGHT_DECAY = 5e-4
PRESETS: dict[str, FinetuneConfig] = {
    "gpu": FinetuneConfig(
        steps=(
            StepConfig("depth", batch_size=64, lr=1e-2, weight_decay=PAPER_WEIGHT_DECAY, iterations=20_000),
            StepConfig("both", batch_size=32, lr=1e-3, weight_decay=PAPER_WEIGHT_DECAY, iterations=10_000),
            StepConfig("fusion", batch_size=32, lr=5e-4, weight_decay=PAPER_WEIGHT_DECAY, iterations=5_000),
        ),
        checkpoint_every=500,
    ),
    # A few minutes on two shared CPU cores with the lite nets; the same schedule shape, scaled down
    # (the fusion lr is raised because 40 iterations at 5e-4 barely move a freshly initialised fc8).
    "cpu": FinetuneConfig(
        steps=(
            StepConfig("depth", batch_size=16, lr=1e-2, weight_decay=PAPER_WEIGHT_DECAY, iterations=120),
            StepConfig("both", batch_size=16, lr=1e-3, weight_decay=PAPER_WEIGHT_DECAY, iterations=80),
            StepConfig("fusion", batch_size=16, lr=5e-3, weight_decay=PAPER_WEIGHT_DECAY, iterations=40),
        ),
        checkpoint_every=20,
    ),
}


def preset(name: str) -> FinetuneConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"preset: {name!r} is not one of {sorted(PRESETS)}") from None


# --------------------------------------------------------------------------------------------------------
# data


@dataclass
class CropData:
    """The crops and labels of one job, in memory: rgb (N, S, S, 3) uint8, depth (N, S, S) uint16 (mm)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray  # (N,) int64 index into classes
    weights: np.ndarray  # (N,) float32: 1 manual/import, eta GP
    sources: list[str]
    proposal_ids: list[str]
    classes: list[str]
    depth_scale: float = CANONICAL_DEPTH_SCALE

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, idx: np.ndarray) -> CropData:
        return CropData(
            self.rgb[idx],
            self.depth[idx],
            self.labels[idx],
            self.weights[idx],
            [self.sources[i] for i in idx],
            [self.proposal_ids[i] for i in idx],
            self.classes,
            self.depth_scale,
        )

    @classmethod
    def from_samples(
        cls,
        samples: Sequence[Any],
        crops: dict[str, tuple[np.ndarray, np.ndarray, float]],
        classes: Sequence[str],
        eta: float,
    ) -> CropData:
        """Build from TrainSample-like objects (proposal_id, label, source) and {proposal_id: (rgb, depth, scale)}."""
        if not samples:
            raise TrainError("samples: the job has no samples")
        if not 0.0 <= eta <= 1.0:
            raise TrainError(f"eta: {eta} is not in [0, 1]")
        class_index = {c: i for i, c in enumerate(classes)}
        side = None
        rgbs, depths, labels, weights, sources, ids = [], [], [], [], [], []
        for s in samples:
            if s.label not in class_index:
                raise TrainError(f"samples[{s.proposal_id}].label: {s.label!r} is not one of {list(classes)}")
            if s.proposal_id not in crops:
                raise TrainError(f"samples[{s.proposal_id}]: no crop was provided for this proposal")
            rgb, depth, scale = crops[s.proposal_id]
            rgb, depth = np.asarray(rgb), np.asarray(depth)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise TrainError(
                    f"crop {s.proposal_id}.rgb_crop: expected (S, S, 3) uint8, got {rgb.shape} {rgb.dtype}"
                )
            if depth.shape != rgb.shape[:2]:
                raise TrainError(
                    f"crop {s.proposal_id}.depth_crop: shape {depth.shape} != rgb {rgb.shape[:2]}"
                )
            if not scale or scale <= 0:
                raise TrainError(f"crop {s.proposal_id}.depth_scale: {scale} must be > 0")
            side = side or rgb.shape[0]
            if rgb.shape[:2] != (side, side):
                rgb = cv2.resize(rgb, (side, side), interpolation=cv2.INTER_AREA)
                depth = cv2.resize(depth, (side, side), interpolation=cv2.INTER_NEAREST)
            mm = np.clip(np.rint(depth.astype(np.float64) * (scale / CANONICAL_DEPTH_SCALE)), 0, 65535)
            rgbs.append(rgb)
            depths.append(mm.astype(np.uint16))
            labels.append(class_index[s.label])
            weights.append(eta if s.source == "gp" else SOURCE_WEIGHT_MANUAL)
            sources.append(s.source)
            ids.append(s.proposal_id)
        return cls(
            np.stack(rgbs),
            np.stack(depths),
            np.asarray(labels, np.int64),
            np.asarray(weights, np.float32),
            sources,
            ids,
            list(classes),
        )


def split_validation(data: CropData, cfg: FinetuneConfig) -> tuple[np.ndarray, np.ndarray]:
    """Indices (train, val): a stratified share of the *manual* labels; GP labels are never validation."""
    rng = np.random.default_rng([cfg.seed, 7919])
    val: list[int] = []
    for k in range(len(data.classes)):
        manual = [i for i in range(len(data)) if data.labels[i] == k and data.sources[i] != "gp"]
        if cfg.val_fraction <= 0 or len(manual) < cfg.min_val_per_class:
            continue
        n_val = max(1, int(len(manual) * cfg.val_fraction))
        val.extend(rng.permutation(manual)[:n_val].tolist())
    val_idx = np.asarray(sorted(val), np.int64)
    train_idx = np.setdiff1d(np.arange(len(data)), val_idx)
    return train_idx, val_idx


def batch_indices(n: int, batch_size: int, seed: int, step: int, iteration: int) -> np.ndarray:
    """Epoch-wise shuffled indices of one mini-batch, a pure function of (seed, step, iteration)."""
    pos = np.arange(iteration * batch_size, (iteration + 1) * batch_size)
    epochs, offs = pos // n, pos % n
    out = np.empty(batch_size, np.int64)
    for e in np.unique(epochs):
        perm = np.random.default_rng([seed, step, int(e)]).permutation(n)
        out[epochs == e] = perm[offs[epochs == e]]
    return out


# --------------------------------------------------------------------------------------------------------
# loss


def weighted_nll(logits: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_i w_i * -log softmax(logits_i)[y_i] / B  (w = 1 manual, eta GP; see the module docstring)."""
    nll = F.cross_entropy(logits, targets, reduction="none")
    return (weights * nll).sum() / logits.shape[0]


def step_modules(model: nn.Module, step: str) -> list[nn.Module]:
    """The modules a step trains; everything else is frozen."""
    if step == "depth":
        return [model.depth, model.depth_head]
    if step == "both":
        return [model.rgb, model.depth, model.rgb_head, model.depth_head]
    if step == "fusion":
        return [model.fusion]
    raise ValueError(f"step: {step!r} is not one of {STEP_NAMES}")


def set_trainable(model: nn.Module, step: str) -> list[nn.Parameter]:
    """Freeze all but the step's modules (requires_grad + eval mode); returns the trainable parameters."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    params: list[nn.Parameter] = []
    # the Depth-Net's own fc8 is its pretraining head (ModelNet classes): fine-tuning never uses it
    skip = {id(p) for p in getattr(model.depth, "fc8", nn.Identity()).parameters()}
    for m in step_modules(model, step):
        m.train()
        for p in m.parameters():
            if id(p) not in skip:
                p.requires_grad_(True)
                params.append(p)
    return params


class StepLoss(nn.Module):
    """The loss of one step as a module, so DDP can wrap exactly what is trained."""

    def __init__(self, model: nn.Module, step: str):
        super().__init__()
        self.model, self.step = model, step

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, y: torch.Tensor, w: torch.Tensor
    ) -> torch.Tensor:
        m = self.model
        if self.step == "depth":
            return weighted_nll(m.depth_head(m.depth(depth)), y, w)
        if self.step == "both":
            f_rgb, f_d = m.features(rgb, depth)
            return weighted_nll(m.rgb_head(f_rgb), y, w) + weighted_nll(m.depth_head(f_d), y, w)
        return weighted_nll(m(rgb, depth), y, w)


def to_tensors(
    data: CropData,
    idx: np.ndarray,
    input_size: int,
    rng: np.random.Generator | None,
    augment: AugmentConfig | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    from common.model.preprocess import prepare_batch

    rgb, depth = data.rgb[idx], data.depth[idx]
    if rng is not None and augment is not None:
        rgb, depth = augment_crops(rgb, depth, data.depth_scale, rng, augment)
    t_rgb, t_d = prepare_batch(rgb, depth, data.depth_scale, input_size)
    return t_rgb, t_d, torch.from_numpy(data.labels[idx]), torch.from_numpy(data.weights[idx])


@torch.no_grad()
def evaluate(model: nn.Module, data: CropData, batch_size: int = 32) -> dict[str, float]:
    """Accuracy of the fused, RGB and depth heads and the (weighted) fused loss, no augmentation."""
    if len(data) == 0:
        return {}
    was = model.training
    dev = next(model.parameters()).device
    model.eval()
    correct = {"fused": 0, "rgb": 0, "depth": 0}
    loss = 0.0
    for start in range(0, len(data), batch_size):
        idx = np.arange(start, min(start + batch_size, len(data)))
        rgb, d, y, w = (t.to(dev) for t in to_tensors(data, idx, model.input_size, None, None))
        f_rgb, f_d = model.features(rgb, d)
        fused = model(rgb, d)
        loss += float(weighted_nll(fused, y, w)) * len(idx)
        correct["fused"] += int((fused.argmax(1) == y).sum())
        correct["rgb"] += int((model.rgb_head(f_rgb).argmax(1) == y).sum())
        correct["depth"] += int((model.depth_head(f_d).argmax(1) == y).sum())
    model.train(was)
    n = len(data)
    return {
        "acc": correct["fused"] / n,
        "acc_rgb": correct["rgb"] / n,
        "acc_depth": correct["depth"] / n,
        "loss": loss / n,
    }


@torch.no_grad()
def recalibrate_batchnorm(
    model: nn.Module, data: CropData, modules: list[nn.Module], batch_size: int, max_batches: int
) -> int:
    """Re-estimate the BatchNorm statistics of the trained modules on un-augmented training crops.

    Running averages lag behind weights that moved fast (lr 1e-2, a few hundred iterations), and the eval-mode
    net is then much worse than the train-mode one; a cumulative pass over the data fixes that ("precise BN").
    Every DDP rank uses the same (full) data, so the buffers stay identical across ranks. Returns #BN layers.
    """
    bns = [m for mod in modules for m in mod.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns or max_batches < 1:
        return 0
    was = model.training
    model.eval()
    saved = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average over the passes below
        bn.train()
    n = len(data)
    for b in range(min(max_batches, -(-n // batch_size))):
        idx = np.arange(b * batch_size, min((b + 1) * batch_size, n))
        rgb, d, _, _ = to_tensors(data, idx, model.input_size, None, None)
        dev = next(model.parameters()).device
        model(rgb.to(dev), d.to(dev))
    for bn, mom in zip(bns, saved, strict=True):
        bn.momentum = mom
    model.train(was)
    return len(bns)


# --------------------------------------------------------------------------------------------------------
# the run


ProgressFn = Callable[[str, int, int, float], None]  # (stage, iteration done, iterations of stage, loss)


@dataclass
class FinetuneResult:
    losses: dict[str, list[float]]
    metrics: dict[str, float]
    resumed_from: tuple[str, int] | None
    seconds: float
    samples_seen: int


def _torch_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Finetuner:
    """Runs the three steps on a model, checkpointing to `checkpoint` so that a killed run resumes exactly.

    `rank`/`world` shard each mini-batch across DDP processes (every rank draws the same global batch and
    takes its slice); `wrap` turns the step's loss module into its DDP wrapper.
    """

    def __init__(
        self,
        model: nn.Module,
        data: CropData,
        cfg: FinetuneConfig,
        checkpoint: Path | None = None,
        run_id: str = "",
        progress: ProgressFn | None = None,
        rank: int = 0,
        world: int = 1,
        wrap: Callable[[nn.Module], nn.Module] | None = None,
    ):
        if len(data) == 0:
            raise TrainError("data: no training samples")
        self.model, self.data, self.cfg = model, data, cfg
        self.checkpoint = Path(checkpoint) if checkpoint else None
        self.run_id, self.progress = run_id, progress
        self.rank, self.world, self.wrap = rank, world, wrap
        self.device = next(model.parameters()).device  # the caller moves the model (cuda for the gpu preset)
        for s in cfg.steps:
            if s.batch_size % world:
                raise TrainError(
                    f"step {s.name}.batch_size: {s.batch_size} is not divisible by world size {world}"
                )

    def _state(self, step_i: int, it: int, opt: torch.optim.Optimizer, losses: dict) -> dict:
        return {
            "run_id": self.run_id,
            "fingerprint": self.cfg.fingerprint(),
            "step_index": step_i,
            "iteration": it,
            "model": self.model.state_dict(),
            "optimizer": opt.state_dict(),
            "losses": losses,
        }

    def _load(self) -> dict | None:
        if self.checkpoint is None or not self.checkpoint.exists():
            return None
        st = torch.load(self.checkpoint, map_location=self.device, weights_only=False)
        if st.get("run_id") != self.run_id or st.get("fingerprint") != self.cfg.fingerprint():
            return None  # a checkpoint of another job or config: start afresh
        return st

    def run(self, stop_after: int | None = None) -> FinetuneResult:
        """Train; `stop_after` (total iterations, for tests) stops early after checkpointing."""
        t0 = time.perf_counter()
        losses: dict[str, list[float]] = {s.name: [] for s in self.cfg.steps}
        st = self._load()
        start_step, start_it = 0, 0
        resumed = None
        if st is not None:
            self.model.load_state_dict(st["model"])
            start_step, start_it, losses = st["step_index"], st["iteration"], st["losses"]
            resumed = (
                self.cfg.steps[start_step].name if start_step < len(self.cfg.steps) else "done",
                start_it,
            )
        n = len(self.data)
        done_total = sum(s.iterations for s in self.cfg.steps[:start_step]) + start_it
        seen = 0
        for step_i in range(start_step, len(self.cfg.steps)):
            sc = self.cfg.steps[step_i]
            params = set_trainable(self.model, sc.name)
            opt = torch.optim.SGD(params, lr=sc.lr, momentum=sc.momentum, weight_decay=sc.weight_decay)
            it0 = 0
            if st is not None and step_i == start_step and start_it > 0:
                opt.load_state_dict(st["optimizer"])
                it0 = start_it
            loss_mod: nn.Module = StepLoss(self.model, sc.name)
            if self.wrap is not None:
                loss_mod = self.wrap(loss_mod)
            local_b = sc.batch_size // self.world
            for it in range(it0, sc.iterations):
                idx = batch_indices(n, sc.batch_size, self.cfg.seed, step_i, it)
                idx = idx[self.rank * local_b : (self.rank + 1) * local_b]
                rng = np.random.default_rng([self.cfg.seed, step_i, it, self.rank, 1])
                torch.manual_seed(_torch_seed(self.cfg.seed, step_i, it, self.rank))
                rgb, d, y, w = (
                    t.to(self.device, non_blocking=True)
                    for t in to_tensors(self.data, idx, self.model.input_size, rng, self.cfg.augment)
                )
                loss = loss_mod(rgb, d, y, w)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                lv = float(loss.detach())
                losses[sc.name].append(lv)
                seen += len(idx)
                done_total += 1
                if self.progress is not None:
                    self.progress(sc.name, it + 1, sc.iterations, lv)
                last = it + 1 == sc.iterations
                if last:
                    recalibrate_batchnorm(
                        self.model,
                        self.data,
                        step_modules(self.model, sc.name),
                        sc.batch_size,
                        self.cfg.bn_recalibration_batches,
                    )
                if (
                    self.checkpoint is not None
                    and self.rank == 0
                    and ((it + 1) % self.cfg.checkpoint_every == 0 or last)
                ):
                    nxt = (step_i + 1, 0) if last else (step_i, it + 1)
                    _atomic_torch_save(self._state(nxt[0], nxt[1], opt, losses), self.checkpoint)
                if stop_after is not None and done_total >= stop_after:
                    return FinetuneResult(losses, {}, resumed, time.perf_counter() - t0, seen)
        self.model.eval()
        return FinetuneResult(losses, {}, resumed, time.perf_counter() - t0, seen)
