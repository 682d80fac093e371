"""The reader interface: a reader knows one layout (or device) and yields `RawFrame`s; the bridge's options
(start/stop, stride, resize, loop, max frames) are applied by `services.bridge.core.FrameSource`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.dataset import Intrinsics

MM = 0.001  # depth scale of the real samples: millimetres
SAMPLE_FPS = 1.0  # still frames, not videos: replay them slowly by default


class SourceError(ValueError):
    """A source that cannot be opened or read; the text names the source and what is wrong."""


@dataclass
class RawFrame:
    """One frame as a source reads it, before the bridge's options are applied."""

    index: int  # index within its video
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) uint16 in units of depth_scale
    intrinsics: Intrinsics
    depth_scale: float
    pose: np.ndarray | None = None  # (4, 4) camera-to-world
    video: str = ""
    stamp: float | None = None  # capture time when the source knows it


@dataclass
class BadFrame:
    """A frame that could not be read (a corrupt or missing image): skipped and counted, the stream goes on."""

    index: int
    video: str
    reason: str


READ_ERRORS = (SourceError, OSError, ValueError, cv2.error)


class Reader(ABC):
    """One recorded or live stream of RawFrames."""

    name: str = "reader"
    fps: float = 5.0  # native rate: what the bridge replays at unless told otherwise
    live: bool = False  # a live camera cannot be rewound (loop, start are frame counts)

    @abstractmethod
    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame | BadFrame]:
        """Frames start, start + stride, ... below stop (per video), a `BadFrame` for each one that could not
        be read. Called again for every loop."""

    def __len__(self) -> int:
        return 0

    def count(self, start: int, stop: int | None, stride: int) -> int:
        """Frames one pass of `frames(start, stop, stride)` yields (0 when unknown)."""
        return len(indices(len(self), start, stop, stride))

    def close(self) -> None:  # noqa: B027 - most readers hold nothing open
        pass


def imread(path: Path, flags: int, what: str) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise SourceError(f"{what}: could not read image {path}")
    return img


def read_color(path: Path) -> np.ndarray:
    img = imread(path, cv2.IMREAD_COLOR, "color")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: Path) -> np.ndarray:
    img = imread(path, cv2.IMREAD_UNCHANGED, "depth")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise SourceError(f"depth: {path} is {img.dtype} {img.shape}, expected a 16-bit single-channel PNG")
    return img


def indices(n: int, start: int, stop: int | None, stride: int) -> range:
    return range(start, n if stop is None else min(stop, n), stride)
