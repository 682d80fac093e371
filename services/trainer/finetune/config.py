"""Fine-tuning settings: one step's SGD schedule, the whole run's config, and the named presets.

The paper's values are the "gpu" preset; "cpu" keeps the schedule's shape, scaled down for two CPU cores.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace

from services.trainer.augment import AugmentConfig

STEP_NAMES = ("depth", "both", "fusion")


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
