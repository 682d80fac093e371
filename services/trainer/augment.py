"""Data augmentation for RGB-D object crops, applied to the raw crops before `prepare_batch`.

Working on the raw uint8 / uint16 crops (not on normalised tensors) keeps the sensor's meaning intact:
depth 0 stays "no reading", noise is in metres, and the RGB and depth crops get the same geometric warp so
they stay registered. Every random draw comes from the caller's `numpy.random.Generator`, so a run is
reproducible from its seed (the trainer's kill-and-resume guarantee depends on that).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    enabled: bool = True
    flip_prob: float = 0.5  # horizontal flip; objects on a table have no preferred left/right
    max_shift_frac: float = 0.08  # translation, fraction of the crop side (proposal boxes are not exact)
    scale_range: tuple[float, float] = (0.9, 1.1)  # zoom about the crop centre
    brightness: float = 0.2  # multiplicative, +- fraction
    contrast: float = 0.2  # +- fraction around the crop's mean grey
    saturation: float = 0.2  # +- fraction towards / away from grey
    # hue rotation, +- fraction of the colour wheel (0.5: any hue). Colour is mostly an instance property
    # (gloves, pipes, cloth come in every colour), so a net that keys on the training instances' hues does
    # not carry over to unseen ones; rotating the hue makes it learn texture and shading instead.
    hue: float = 0.5
    grey_prob: float = 0.2  # a crop turned to grey (same reason, stronger)
    depth_noise_m: float = 0.002  # std of additive Gaussian noise on valid depth, metres (Kinect-like)
    depth_dropout: float = 0.02  # fraction of valid depth pixels set to 0 (missing readings)

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"augment.flip_prob: {self.flip_prob} is not in [0, 1]")
        if not 0.0 <= self.max_shift_frac < 0.5:
            raise ValueError(f"augment.max_shift_frac: {self.max_shift_frac} is not in [0, 0.5)")
        lo, hi = self.scale_range
        if not 0.0 < lo <= hi:
            raise ValueError(f"augment.scale_range: {self.scale_range} must satisfy 0 < low <= high")
        if not 0.0 <= self.depth_dropout < 1.0:
            raise ValueError(f"augment.depth_dropout: {self.depth_dropout} is not in [0, 1)")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"augment.hue: {self.hue} is not in [0, 0.5] (a fraction of the colour wheel)")
        if not 0.0 <= self.grey_prob <= 1.0:
            raise ValueError(f"augment.grey_prob: {self.grey_prob} is not in [0, 1]")
        for name in ("brightness", "contrast", "saturation", "depth_noise_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"augment.{name}: {getattr(self, name)} must be >= 0")


def _warp_matrix(side: int, flip: bool, shift: tuple[float, float], scale: float) -> np.ndarray:
    c = (side - 1) / 2.0
    m = np.array([[scale, 0.0, (1 - scale) * c + shift[0]], [0.0, scale, (1 - scale) * c + shift[1]]])
    if flip:  # mirror x about the centre first: x -> 2c - x, then the similarity above
        m[0, 0] = -scale
        m[0, 2] += scale * 2 * c
    return m


def _rotate_hue(img: np.ndarray, turn: float) -> np.ndarray:
    """Rotate the hue of an RGB uint8 image by `turn` of the colour wheel (OpenCV's hue runs 0..179)."""
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    h = hsv[..., 0].astype(np.int16) + int(round(turn * 180))
    hsv[..., 0] = np.mod(h, 180).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def augment_crops(
    rgb: np.ndarray, depth: np.ndarray, depth_scale: float, rng: np.random.Generator, cfg: AugmentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Augment a batch: rgb (B, S, S, 3) uint8, depth (B, S, S) uint16 in `depth_scale` metres per unit.

    Returns new arrays of the same shapes and dtypes; the inputs are not modified.
    """
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected (B, S, S, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:3] or depth.dtype != np.uint16:
        raise ValueError(f"depth: expected {rgb.shape[:3]} uint16, got {depth.shape} {depth.dtype}")
    if not cfg.enabled:
        return rgb.copy(), depth.copy()
    b, h, w = depth.shape
    out_rgb = np.empty_like(rgb)
    out_d = np.empty_like(depth)
    for i in range(b):
        flip = bool(rng.random() < cfg.flip_prob)
        shift = tuple(rng.uniform(-cfg.max_shift_frac, cfg.max_shift_frac, size=2) * np.array([w, h]))
        scale = float(rng.uniform(*cfg.scale_range))
        m = _warp_matrix(w, flip, shift, scale)
        img = cv2.warpAffine(rgb[i], m, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
        # nearest keeps depth edges sharp: interpolating across an object boundary invents geometry
        d = cv2.warpAffine(depth[i], m, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)

        if cfg.hue > 0:
            img = _rotate_hue(img, float(rng.uniform(-cfg.hue, cfg.hue)))
        f = img.astype(np.float32)
        if cfg.grey_prob > 0 and rng.random() < cfg.grey_prob:
            f[:] = f.mean(axis=2, keepdims=True)
        f *= 1.0 + rng.uniform(-cfg.brightness, cfg.brightness)
        grey = f.mean(axis=2, keepdims=True)
        f = grey + (f - grey) * (1.0 + rng.uniform(-cfg.saturation, cfg.saturation))
        mean = grey.mean()
        f = mean + (f - mean) * (1.0 + rng.uniform(-cfg.contrast, cfg.contrast))
        out_rgb[i] = np.clip(f + 0.5, 0, 255).astype(np.uint8)

        valid = d > 0
        df = d.astype(np.float32)
        if cfg.depth_noise_m > 0:
            df += rng.normal(0.0, cfg.depth_noise_m / depth_scale, size=d.shape).astype(np.float32)
        if cfg.depth_dropout > 0:
            valid &= rng.random(d.shape) >= cfg.depth_dropout
        df = np.where(valid, np.clip(df + 0.5, 1, 65535), 0)
        out_d[i] = df.astype(np.uint16)
    return out_rgb, out_d
