"""Weakly-supervised fine-tuning of the two-stream net: the paper's three steps and its weighted loss.

The loss (loss.py) is the paper's weakly-supervised softmax loss: a GP-labelled sample weighs eta, a manual or
imported one 1, mean-normalised over the mini-batch.

Steps (paper, Washington RGB-D experiment):
  1. ``depth``  Depth-Net + its own fc8 (``depth_head``); RGB-Net and the fusion layer frozen.
  2. ``both``   RGB-Net and Depth-Net, each with its own fc8 (sum of the two streams' losses); fusion frozen.
  3. ``fusion`` the fusion fc8 on [fc7_RGB, fc7_D] only; both streams frozen (eval mode: no dropout).

Frozen modules are kept in eval mode and out of the optimiser, so neither their parameters nor their buffers
change. Batches and augmentation are drawn from generators seeded by (seed, step, iteration) and torch's RNG
(dropout) is re-seeded the same way every iteration, so a run resumed from a checkpoint retraces the
uninterrupted run exactly.

One job a module: config.py (steps, run config, presets), data.py (CropData, validation split, batches,
tensors), loss.py (weighted loss, trainable modules per step, evaluation), batchnorm.py (BN recalibration),
run.py (the Finetuner loop and its checkpoints). This package re-exports their public names.
"""

from services.trainer.finetune.batchnorm import recalibrate_batchnorm
from services.trainer.finetune.config import (
    PAPER_WEIGHT_DECAY,
    PRESETS,
    STEP_NAMES,
    FinetuneConfig,
    StepConfig,
    TrainError,
    preset,
)
from services.trainer.finetune.data import (
    CANONICAL_DEPTH_SCALE,
    SOURCE_WEIGHT_MANUAL,
    WORK_SIDE_FACTOR,
    CropData,
    batch_indices,
    split_validation,
    to_tensors,
)
from services.trainer.finetune.loss import StepLoss, evaluate, set_trainable, step_modules, weighted_nll
from services.trainer.finetune.run import Finetuner, FinetuneResult, ProgressFn

__all__ = [
    "CANONICAL_DEPTH_SCALE",
    "PAPER_WEIGHT_DECAY",
    "PRESETS",
    "SOURCE_WEIGHT_MANUAL",
    "STEP_NAMES",
    "WORK_SIDE_FACTOR",
    "CropData",
    "FinetuneConfig",
    "FinetuneResult",
    "Finetuner",
    "ProgressFn",
    "StepConfig",
    "StepLoss",
    "TrainError",
    "batch_indices",
    "evaluate",
    "preset",
    "recalibrate_batchnorm",
    "set_trainable",
    "split_validation",
    "step_modules",
    "to_tensors",
    "weighted_nll",
]
