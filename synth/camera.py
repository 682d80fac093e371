"""The Kinect v2 colour camera and the camera's arc around the table (the paper's video capture)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.dataset import Intrinsics


@dataclass(frozen=True)
class KinectV2Colour:
    """Kinect v2 colour camera at full resolution (iai_kinect2 default calibration)."""

    width: int = 1920
    height: int = 1080
    fx: float = 1081.3720703125
    fy: float = 1081.3720703125
    cx: float = 959.5
    cy: float = 539.5


def kinect_intrinsics(width: int = 960, height: int = 540, base: KinectV2Colour | None = None) -> Intrinsics:
    """Kinect v2 colour intrinsics scaled to width x height (960x540 = the paper's QHD).

    Scales by the width and height factor and keeps the pixel-centre convention; for another aspect ratio
    (tests at 320x240) it scales to cover and crops the centre, so pixels stay square."""
    if width <= 0 or height <= 0:
        raise ValueError(f"width/height: must be positive, got {width}x{height}")
    b = base or KinectV2Colour()
    s = max(width / b.width, height / b.height)
    ox = (b.width * s - width) / 2
    oy = (b.height * s - height) / 2
    return Intrinsics(
        width=int(width),
        height=int(height),
        fx=b.fx * s,
        fy=b.fy * s,
        cx=(b.cx + 0.5) * s - 0.5 - ox,
        cy=(b.cy + 0.5) * s - 0.5 - oy,
    )


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world 4x4 in the OpenCV convention (x right, y down, z forward) looking from eye at target."""
    eye, target, up = (np.asarray(a, dtype=float) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


@dataclass
class ArcConfig:
    """The paper: ~180 degrees around the objects, 30-60 degrees above the horizon; Kinect at ~1 m."""

    arc_deg: float = 180.0
    arc_jitter_deg: float = 10.0
    elevation_min_deg: float = 30.0
    elevation_max_deg: float = 60.0
    distance_min_m: float = 0.8
    distance_max_m: float = 1.3
    target_jitter_m: float = 0.02
    hand_shake_m: float = 0.004  # a hand-held / arm-held camera is not on a perfect curve
    azimuth_deg: float | None = None  # centre of the arc (a bin's or shelf's open side); None = random


def arc_poses(
    num_frames: int, target, rng: np.random.Generator, config: ArcConfig | None = None
) -> list[np.ndarray]:
    """Camera-to-world poses along an arc around `target` (world z up)."""
    c = config or ArcConfig()
    if num_frames < 1:
        raise ValueError(f"num_frames: must be >= 1, got {num_frames}")
    target = np.asarray(target, dtype=float)
    span = np.deg2rad(c.arc_deg + rng.uniform(-c.arc_jitter_deg, c.arc_jitter_deg))
    span = min(span, np.deg2rad(c.arc_deg + c.arc_jitter_deg))
    az0 = rng.uniform(0, 2 * np.pi)
    if c.azimuth_deg is not None:
        az0 = np.deg2rad(c.azimuth_deg) - span / 2
    s = np.linspace(0.0, 1.0, num_frames)
    az = az0 + span * s
    # Elevation and distance sweep smoothly within their ranges.
    e_lo, e_hi = np.deg2rad(c.elevation_min_deg), np.deg2rad(c.elevation_max_deg)
    e_a, e_b = np.sort(rng.uniform(0, 1, 2))
    ph = rng.uniform(0, 2 * np.pi)
    el = e_lo + (e_hi - e_lo) * (e_a + (e_b - e_a) * (0.5 + 0.5 * np.sin(2 * np.pi * s + ph)))
    d_a, d_b = np.sort(rng.uniform(0, 1, 2))
    dist = c.distance_min_m + (c.distance_max_m - c.distance_min_m) * (
        d_a + (d_b - d_a) * (0.5 + 0.5 * np.cos(np.pi * s + ph))
    )
    poses = []
    for i in range(num_frames):
        tgt = target + rng.normal(0, c.target_jitter_m, 3) * np.array([1, 1, 0.3])
        d = np.array([np.cos(el[i]) * np.cos(az[i]), np.cos(el[i]) * np.sin(az[i]), np.sin(el[i])])
        eye = tgt + dist[i] * d + rng.normal(0, c.hand_shake_m, 3)
        poses.append(look_at(eye, tgt))
    return poses
