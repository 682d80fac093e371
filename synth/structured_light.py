"""A structured-light depth sensor beside the Kinect-v2 time-of-flight one (`SensorConfig`): a projector a
baseline to the right of the camera throws a fixed pseudo-random dot pattern; depth exists only where a dot
lands and is decoded (cheap active-stereo and Kinect-v1-like cameras: sparse, a dot pattern).

Per frame, in this order:

1. lost returns: out of range, grazing incidence, dark surfaces (albedo below `dark_albedo`, with a little
   randomness), near the mirror direction on shiny ones, pixels right at a depth edge, and the projector's
   shadow: with the projector at +x, a pixel whose projector column is not left of every column seen to its
   right is hidden from the projector (the band beside an object's left edge, f b (1/z_near - 1/z_far) wide);
2. the dot pattern: a fixed random field over (row, projector column), so dots move across surfaces with
   depth as a real pattern does; a pixel with a surface keeps its reading where the field is below a density
   chosen so that `valid_share` of the image's pixels have depth (less only where step 1 left too few);
3. noise and quantisation in disparity (sub-pixel steps of 1/8), as the decoder sees it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SENSORS = ("tof", "structured_light")


@dataclass
class StructuredLightConfig:
    kind: str = "structured_light"
    valid_share: float = 0.27  # share of the image's pixels with a reading (the pattern's density)
    baseline_m: float = 0.075  # projector to camera, along +x
    min_range_m: float = 0.3
    max_range_m: float = 3.5
    disparity_noise_px: float = 0.07
    disparity_step_px: float = 0.125  # sub-pixel decoding resolution
    grazing_cos: float = 0.2
    dark_albedo: float = 0.14
    shiny_threshold: float = 0.5
    shiny_mirror_cos: float = 0.9
    edge_m: float = 0.02  # a depth jump above this between neighbours: the dot straddling it is lost
    colour_noise: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 < self.valid_share <= 1.0:
            raise ValueError(f"valid_share: must be in (0, 1], got {self.valid_share}")


def projector_shadow(z: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
    """(H, W) bool: pixels with a surface that the projector at +x cannot see (z: (H, W), 0 = nothing)."""
    H, W = z.shape
    with np.errstate(divide="ignore"):
        up = np.arange(W, dtype=np.float32)[None, :] - np.float32(fx * baseline_m) / np.where(z > 0, z, np.inf)
    # running minimum of the projector column over the pixels to the right (exclusive)
    rev = np.minimum.accumulate(up[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([rev[:, 1:], np.full((H, 1), np.inf, np.float32)], axis=1)
    return (z > 0) & (up > right_min + np.float32(0.5))


def structured_light_depth(
    c: StructuredLightConfig,
    z: np.ndarray,
    valid: np.ndarray,
    ndv: np.ndarray,
    albedo: np.ndarray,
    shine: np.ndarray,
    shape: tuple[int, int],
    fx: float,
    pattern: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth, dropped, flying) flat arrays like the ToF model's; `pattern` is a (H, W) uniform field fixed per
    video (the projector's dots), indexed by row and projector column."""
    H, W = shape
    n = H * W
    zi = np.where(valid, z, 0).astype(np.float32).reshape(H, W)
    lost = valid & ((z < c.min_range_m) | (z > c.max_range_m) | (ndv < c.grazing_cos))
    lum = albedo @ np.array([0.3, 0.5, 0.2], dtype=np.float32)
    lost |= valid & (lum < c.dark_albedo * (0.8 + 0.4 * rng.random(n, dtype=np.float32)))
    shiny = shine > c.shiny_threshold
    if shiny.any():
        lost |= valid & shiny & (2 * ndv**2 - 1 > c.shiny_mirror_cos)
    edge = np.zeros((H, W), bool)
    jump_h = np.abs(np.diff(zi, axis=1)) > c.edge_m
    jump_v = np.abs(np.diff(zi, axis=0)) > c.edge_m
    edge[:, 1:] |= jump_h
    edge[:, :-1] |= jump_h
    edge[1:] |= jump_v
    edge[:-1] |= jump_v
    lost |= edge.ravel() & valid
    lost |= projector_shadow(zi, fx, c.baseline_m).ravel()
    avail = valid & ~lost
    density = min(1.0, c.valid_share * n / max(int(avail.sum()), 1))
    disp = np.float32(fx * c.baseline_m) / np.where(avail, z, np.inf).astype(np.float32)
    col = np.arange(W, dtype=np.float32)[None, :] - disp.reshape(H, W)
    col = np.clip(np.round(col).astype(np.int64), -W, 2 * W - 1) % W
    dot = pattern[np.arange(H)[:, None], col].ravel() < density
    keep = avail & dot
    d = disp[keep] + rng.standard_normal(int(keep.sum()), dtype=np.float32) * np.float32(c.disparity_noise_px)
    d = np.maximum(np.round(d / c.disparity_step_px) * c.disparity_step_px, c.disparity_step_px)
    depth = np.zeros(n, np.float32)
    depth[keep] = np.float32(fx * c.baseline_m) / d
    depth[keep & ((depth < c.min_range_m) | (depth > c.max_range_m))] = 0
    dropped = valid & (depth == 0)
    return depth, dropped, np.zeros(n, bool)
