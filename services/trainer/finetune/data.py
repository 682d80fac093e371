"""The data of one fine-tuning job: its crops in memory, the validation split, mini-batches, tensors.

Batches are a pure function of (seed, step, iteration), so a run resumed from a checkpoint draws the same ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from services.trainer.augment import AugmentConfig, augment_crops
from services.trainer.finetune.config import FinetuneConfig, TrainError

SOURCE_WEIGHT_MANUAL = 1.0  # manual and import labels; GP-labelled ones weigh eta
# a job's crops are kept at most this many times the net's input side: room for the augmentation's zoom and
# shift at twice the input resolution (the learning curve's crops were already shrunk to 128 for the lite nets)
WORK_SIDE_FACTOR = 2
CANONICAL_DEPTH_SCALE = 0.001  # crops of a job are brought to millimetres so one batch has one scale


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

    def shrunk(self, side: int) -> CropData:
        """The same job with crops larger than `side` resized to it (RGB by area, depth nearest), once.

        The nets read `input_size` pixels: augmenting and preparing 224-pixel crops every iteration for a
        64-pixel net spent most of an iteration's CPU on pixels the resize to the input throws away."""
        if self.rgb.shape[1] <= side:
            return self
        rgb = np.stack([cv2.resize(x, (side, side), interpolation=cv2.INTER_AREA) for x in self.rgb])
        depth = np.stack([cv2.resize(x, (side, side), interpolation=cv2.INTER_NEAREST) for x in self.depth])
        return CropData(
            rgb,
            depth,
            self.labels,
            self.weights,
            self.sources,
            self.proposal_ids,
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
