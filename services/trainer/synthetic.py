"""Small synthetic training jobs (tests, benchmark, demos without a labeler): crops whose class shows in both
colour and depth shape, with manual and GP-labelled samples."""

from __future__ import annotations

import numpy as np

from common.messages import TrainJob, TrainSample

DEPTH_SCALE = 0.001


def synthetic_crop(k: int, side: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Class k: hue from k, a depth bump (k even) or a slanted plane (k odd) of a k-dependent size."""
    yy, xx = np.mgrid[0:side, 0:side].astype(np.float32) / side - 0.5
    r = np.sqrt(xx**2 + yy**2)
    radius = 0.25 + 0.05 * (k % 3) + rng.uniform(-0.03, 0.03)
    mask = r < radius
    hue = np.array([np.cos(k * 2.1), np.cos(k * 2.1 + 2.1), np.cos(k * 2.1 + 4.2)]) * 90 + 140
    rgb = np.clip(hue[None, None, :] + rng.normal(0, 15, (side, side, 3)), 0, 255)
    rgb = (rgb * mask[..., None]).astype(np.uint8)
    base = rng.uniform(0.7, 1.1)  # metres to the camera
    shape = -0.04 * np.cos(np.pi * r / (2 * radius)) if k % 2 == 0 else 0.08 * xx * (1 + k / 4)
    depth_m = (base + shape + rng.normal(0, 0.001, (side, side))) * mask
    return rgb, np.rint(depth_m / DEPTH_SCALE).astype(np.uint16)


def make_synthetic_job(
    classes: list[str],
    per_class: int = 12,
    side: int = 48,
    gp_fraction: float = 0.5,
    eta: float = 1.0,
    preset: str = "cpu",
    seed: int = 0,
    job_id: str | None = None,
) -> tuple[TrainJob, dict[str, tuple[np.ndarray, np.ndarray, float]]]:
    rng = np.random.default_rng(seed)
    samples, crops = [], {}
    for k, c in enumerate(classes):
        for i in range(per_class):
            pid = f"synth/{c}/{i}"
            rgb, depth = synthetic_crop(k, side, rng)
            crops[pid] = (rgb, depth, DEPTH_SCALE)
            gp = i >= per_class * (1 - gp_fraction)
            samples.append(
                TrainSample(
                    proposal_id=pid, label=c, source="gp" if gp else "manual", confidence=0.8 if gp else None
                )
            )
    kw = {"job_id": job_id} if job_id else {}
    job = TrainJob(
        classes=list(classes),
        samples=samples,
        eta=eta,
        preset=preset,
        arch="lite",
        snapshot_id="synthetic",
        **kw,
    )
    return job, crops
