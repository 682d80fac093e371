"""`tum:PATH`: a TUM RGB-D sequence (rgb.txt, depth.txt, optional groundtruth.txt; depth / 5000)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from common.dataset import Intrinsics
from services.bridge.readers.base import (
    READ_ERRORS,
    BadFrame,
    RawFrame,
    Reader,
    SourceError,
    indices,
    read_color,
    read_depth,
)

KIND = "tum"
TUM_DEPTH_SCALE = 1.0 / 5000.0  # TUM RGB-D: 16-bit PNG, 5000 units per metre
TUM_MAX_DT_S = 0.02  # TUM's associate.py default: colour/depth pairs at most 20 ms apart
TUM_FPS = 30.0
# calibrated colour intrinsics per TUM camera (vision.in.tum.de/data/datasets/rgbd-dataset/file_formats)
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # the ROS default TUM recommends for unknown cameras


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise SourceError(f"tum: {path}:{n}: expected 'timestamp filename', got {line!r}") from None
    return out


def _read_tum_poses(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    stamps, poses = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 8 or line.startswith("#"):
            continue
        t, tx, ty, tz, qx, qy, qz, qw = map(float, parts)
        stamps.append(t)
        poses.append(_pose_from_quaternion((tx, ty, tz), (qx, qy, qz, qw)))
    return np.asarray(stamps), poses


def _pose_from_quaternion(t: tuple[float, float, float], q: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = np.asarray(q) / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _nearest(stamps: np.ndarray, t: float, max_dt: float) -> int | None:
    if len(stamps) == 0:
        return None
    j = int(np.searchsorted(stamps, t))
    best = min((k for k in (j - 1, j) if 0 <= k < len(stamps)), key=lambda k: abs(stamps[k] - t))
    return best if abs(stamps[best] - t) <= max_dt else None


class TumReader(Reader):
    """TUM RGB-D: rgb.txt and depth.txt matched by nearest timestamp (within 20 ms); groundtruth.txt poses.

    Intrinsics: intrinsics.json beside rgb.txt if present, else the calibrated values of the freiburg camera
    named in the folder name, else TUM's default 525/525/319.5/239.5."""

    name = "tum"
    fps = TUM_FPS

    def __init__(self, path: str | Path, max_dt_s: float = TUM_MAX_DT_S):
        self.root = Path(path)
        for f in ("rgb.txt", "depth.txt"):
            if not (self.root / f).is_file():
                raise SourceError(f"tum: {self.root} has no {f} (not a TUM RGB-D sequence)")
        rgb = _read_tum_list(self.root / "rgb.txt")
        depth = _read_tum_list(self.root / "depth.txt")
        if not rgb or not depth:
            raise SourceError(f"tum: {self.root}: rgb.txt or depth.txt lists no images")
        dstamps = np.asarray([t for t, _ in depth])
        order = np.argsort(dstamps)
        dstamps, depth = dstamps[order], [depth[i] for i in order]
        self.pairs: list[tuple[float, str, str]] = []
        for t, name in sorted(rgb):
            j = _nearest(dstamps, t, max_dt_s)
            if j is not None:
                self.pairs.append((t, name, depth[j][1]))
        if not self.pairs:
            raise SourceError(f"tum: {self.root}: no colour/depth pair within {max_dt_s * 1000:.0f} ms")
        gt = self.root / "groundtruth.txt"
        self.pose_stamps, self.poses = _read_tum_poses(gt) if gt.is_file() else (np.zeros(0), [])
        h, w = read_depth(self.root / self.pairs[0][2]).shape
        self.intrinsics = self._intrinsics(w, h)

    def _intrinsics(self, w: int, h: int) -> Intrinsics:
        custom = self.root / "intrinsics.json"
        if custom.is_file():
            return Intrinsics(**json.loads(custom.read_text()))
        fx, fy, cx, cy = next(
            (v for k, v in TUM_INTRINSICS.items() if k in self.root.name.lower()), TUM_DEFAULT_INTRINSICS
        )
        return Intrinsics(w, h, fx, fy, cx, cy)

    def __len__(self) -> int:
        return len(self.pairs)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame | BadFrame]:
        for i in indices(len(self.pairs), start, stop, stride):
            t, cname, dname = self.pairs[i]
            j = _nearest(self.pose_stamps, t, TUM_MAX_DT_S)
            pose = self.poses[j] if j is not None else None
            try:
                color, depth = read_color(self.root / cname), read_depth(self.root / dname)
            except READ_ERRORS as e:
                yield BadFrame(i, self.root.name, str(e))
                continue
            yield RawFrame(i, color, depth, self.intrinsics, TUM_DEPTH_SCALE, pose, self.root.name, stamp=t)


def from_spec(arg: str, variant: str = "") -> Reader:
    return TumReader(arg)
