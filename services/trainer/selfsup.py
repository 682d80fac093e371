"""Self-supervised training of both streams on the user's own unlabelled proposals (beyond the paper).

Positives are the same physical object seen from two viewpoints: proposals of one video linked into tracks
by world-frame centroid (`common.tracks`); a track with one member pairs with an augmented copy of itself
(plain instance discrimination). Each mini-batch draws `batch_tracks` distinct tracks and two members of
each, augments both views (`augment.augment_crops` plus stronger colour jitter), and minimises the
InfoNCE / NT-Xent loss (SimCLR, Chen et al. 2020) of each stream's projection, plus a cross-modal term that
pulls a view's RGB projection towards the other view's depth projection (CMC, Tian et al. 2020), so the two
streams agree on what an object is. No label is used. The projection heads are thrown away afterwards; the
BatchNorm statistics are re-estimated on un-augmented crops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.trainer.augment import AugmentConfig, augment_crops
from services.trainer.steps import ProgressFn, Steps


@dataclass(frozen=True)
class SelfSupConfig:
    iterations: int = 300
    batch_tracks: int = 32  # tracks per batch: 2 views each, so 2 x this many crops per stream
    lr: float = 0.03
    momentum: float = 0.9
    weight_decay: float = 5e-4
    temperature: float = 0.2  # SimCLR's range is 0.1-0.5
    projection_dim: int = 128
    cross_modal_weight: float = 0.5
    seed: int = 0
    augment: AugmentConfig = AugmentConfig(
        scale_range=(0.8, 1.2), brightness=0.3, contrast=0.3, saturation=0.4, max_shift_frac=0.1
    )

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"selfsup.iterations: {self.iterations} must be >= 0")
        if self.batch_tracks < 2:
            raise ValueError(f"selfsup.batch_tracks: {self.batch_tracks} must be >= 2 (negatives needed)")
        if not self.temperature > 0:
            raise ValueError(f"selfsup.temperature: {self.temperature} must be > 0")


def nt_xent(a: torch.Tensor, b: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE of paired rows: row i of `a` and row i of `b` are positives, all others negatives.

    With 2B views (a and b stacked) every view's positive is its partner and its negatives are the 2B - 2
    other views (SimCLR's NT-Xent)."""
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"nt_xent: expected two (B, d) tensors of one shape, got {a.shape} and {b.shape}")
    n = a.shape[0]
    z = F.normalize(torch.cat([a, b]), dim=1)
    sim = z @ z.T / temperature
    sim = sim.masked_fill(torch.eye(2 * n, dtype=torch.bool, device=z.device), float("-inf"))
    target = torch.cat([torch.arange(n, 2 * n), torch.arange(0, n)]).to(z.device)
    return F.cross_entropy(sim, target)


def cross_modal_nce(a: torch.Tensor, b: torch.Tensor, temperature: float) -> torch.Tensor:
    """InfoNCE between two modalities: row i of `a` should match row i of `b` among all rows of `b`."""
    za, zb = F.normalize(a, dim=1), F.normalize(b, dim=1)
    logits = za @ zb.T / temperature
    target = torch.arange(a.shape[0], device=a.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def positive_pairs(tracks: np.ndarray, frames: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) crop indices: n distinct tracks, two members of each (from different frames when it has them;
    a single-member track pairs with itself and the augmentation makes the two views differ)."""
    tracks = np.asarray(tracks)
    ids = np.unique(tracks)
    if len(ids) < 2:
        raise ValueError(f"tracks: need at least 2 distinct tracks for negatives, got {len(ids)}")
    members = {t: np.flatnonzero(tracks == t) for t in ids}
    pick = rng.choice(ids, size=min(n, len(ids)), replace=False)
    out = np.empty((len(pick), 2), np.int64)
    for k, t in enumerate(pick):
        m = members[t]
        i = m[rng.integers(len(m))]
        others = m[frames[m] != frames[i]]
        j = others[rng.integers(len(others))] if len(others) else i
        out[k] = (i, j)
    return out


class _Projector(nn.Module):
    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, d_in), nn.ReLU(inplace=True), nn.Linear(d_in, d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


@dataclass
class SelfSupResult:
    losses: list[float]
    seconds: float
    tracks: int
    crops: int


def train_selfsup(
    model: nn.Module,
    rgb: np.ndarray,
    depth: np.ndarray,
    depth_scale: float,
    tracks: np.ndarray,
    frames: np.ndarray,
    cfg: SelfSupConfig | None = None,
    progress: ProgressFn | None = None,
) -> SelfSupResult:
    """Train `model.rgb` and `model.depth` in place on unlabelled crops with track positives."""
    from common.model.preprocess import prepare_batch
    from services.trainer.finetune import CropData, recalibrate_batchnorm

    cfg = cfg or SelfSupConfig()
    if not (len(rgb) == len(depth) == len(tracks) == len(frames)):
        raise ValueError(
            f"selfsup: rgb/depth/tracks/frames lengths differ ({len(rgb)}, {len(depth)}, {len(tracks)}, "
            f"{len(frames)})"
        )
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 2024])
    d_rgb, d_d = model.feature_dims
    proj_rgb, proj_d = _Projector(d_rgb, cfg.projection_dim), _Projector(d_d, cfg.projection_dim)
    params = [
        *model.rgb.parameters(),
        *model.depth.parameters(),
        *proj_rgb.parameters(),
        *proj_d.parameters(),
    ]
    params = [p for p in params if p is not None]
    skip = {id(p) for p in getattr(model.depth, "fc8", nn.Identity()).parameters()}
    params = [p for p in params if id(p) not in skip]
    opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, cfg.iterations))
    model.train()
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    size = model.input_size
    steps = Steps("selfsup", cfg.iterations, opt, progress, sched)
    losses = steps.losses
    t0 = time.perf_counter()
    frames = np.asarray(frames)
    for it in range(cfg.iterations):
        pairs = positive_pairs(tracks, frames, cfg.batch_tracks, rng)
        idx = pairs.T.reshape(-1)  # view a of every pair, then view b
        r, d = augment_crops(rgb[idx], depth[idx], depth_scale, rng, cfg.augment)
        t_rgb, t_d = prepare_batch(r, d, depth_scale, size)
        f_rgb, f_d = model.features(t_rgb, t_d)
        z_rgb, z_d = proj_rgb(f_rgb), proj_d(f_d)
        n = len(pairs)
        loss = nt_xent(z_rgb[:n], z_rgb[n:], cfg.temperature) + nt_xent(z_d[:n], z_d[n:], cfg.temperature)
        if cfg.cross_modal_weight > 0:
            loss = loss + cfg.cross_modal_weight * (
                cross_modal_nce(z_rgb[:n], z_d[n:], cfg.temperature)
                + cross_modal_nce(z_d[:n], z_rgb[n:], cfg.temperature)
            )
        steps.step(it, loss)
    for p in model.parameters():
        p.requires_grad_(True)
    # BN statistics of un-augmented crops, as the recognizer will see them
    data = CropData(
        rgb,
        depth,
        np.zeros(len(rgb), np.int64),
        np.ones(len(rgb), np.float32),
        ["gp"] * len(rgb),
        [str(i) for i in range(len(rgb))],
        list(model.classes),
        depth_scale,
    )
    order = np.random.default_rng([cfg.seed, 5]).permutation(len(rgb))
    recalibrate_batchnorm(model, data.subset(order), [model.rgb, model.depth], 64, 50)
    model.eval()
    return SelfSupResult(losses, time.perf_counter() - t0, int(len(np.unique(tracks))), int(len(rgb)))
