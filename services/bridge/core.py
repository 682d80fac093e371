"""The sensor bridge's source: a reader (services/bridge/readers/, one module per kind) plus the common options,
as an iterable of `Frame` messages. Pure Python/numpy/OpenCV, no zenoh.

A source spec is ``KIND:ARG`` (``folder:PATH``, ``tum:PATH``, ``shared:NAME``, ``synthetic[:k=v,...]``,
``realsense``, ...; the table is in services/bridge/readers/__init__.py), or a bare path whose layout is sniffed.
Every reader yields `RawFrame`s; `FrameSource` applies the common options (start/stop, stride, resize, max
frames, loop) and turns them into `Frame` messages with a running `seq`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from common.dataset import Intrinsics
from common.messages import CameraIntrinsics, Frame
from services.bridge.readers import SOURCE_KINDS, make_reader, sniff_reader
from services.bridge.readers.base import BadFrame, RawFrame, Reader, SourceError

log = logging.getLogger("weaksight.bridge")

__all__ = [
    "SOURCE_KINDS",
    "FrameSource",
    "RawFrame",
    "Reader",
    "SourceError",
    "SourceOptions",
    "make_reader",
    "open_source",
    "replay",
    "resize_frame",
    "scale_intrinsics",
    "sniff_reader",
]


@dataclass
class SourceOptions:
    """What every source honours (the bridge's CLI flags)."""

    camera_id: str = "cam0"
    start: int = 0  # first frame index (per video)
    stop: int | None = None  # one past the last frame index (per video)
    stride: int = 1  # keep every stride-th frame
    resize: float = 1.0  # spatial factor, e.g. 0.5 halves width and height; intrinsics follow
    max_frames: int | None = None  # stop after this many frames in total (over loops too)
    loop: bool = False

    def __post_init__(self) -> None:
        if self.start < 0:
            raise SourceError(f"start: must be >= 0, got {self.start}")
        if self.stop is not None and self.stop <= self.start:
            raise SourceError(f"stop: must be > start ({self.start}), got {self.stop}")
        if self.stride < 1:
            raise SourceError(f"stride: must be >= 1, got {self.stride}")
        if not (0.0 < self.resize <= 4.0) or not math.isfinite(self.resize):
            raise SourceError(f"resize: must be in (0, 4], got {self.resize}")
        if self.max_frames is not None and self.max_frames < 1:
            raise SourceError(f"max_frames: must be >= 1, got {self.max_frames}")


def scale_intrinsics(k: Intrinsics, width: int, height: int) -> Intrinsics:
    """Intrinsics after resizing the image to width x height (pixel-centre convention: (c + 0.5) s - 0.5)."""
    sx, sy = width / k.width, height / k.height
    return Intrinsics(width, height, k.fx * sx, k.fy * sy, (k.cx + 0.5) * sx - 0.5, (k.cy + 0.5) * sy - 0.5)


def resize_frame(raw: RawFrame, factor: float) -> RawFrame:
    """Colour by area averaging; depth by nearest neighbour, so no depth is invented between surfaces."""
    if factor == 1.0:
        return raw
    h, w = raw.depth.shape
    nw, nh = max(1, int(round(w * factor))), max(1, int(round(h * factor)))
    interp = cv2.INTER_AREA if factor < 1.0 else cv2.INTER_LINEAR
    color = cv2.resize(raw.color, (nw, nh), interpolation=interp)
    depth = cv2.resize(raw.depth, (nw, nh), interpolation=cv2.INTER_NEAREST)
    return replace(raw, color=color, depth=depth, intrinsics=scale_intrinsics(raw.intrinsics, nw, nh))


def _check_raw(raw: RawFrame, where: str) -> None:
    c, d = raw.color, raw.depth
    if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
        raise SourceError(f"{where}: colour is {c.dtype} {c.shape}, expected (H, W, 3) uint8")
    if d.shape != c.shape[:2]:
        raise SourceError(
            f"{where}: depth {d.shape} does not match colour {c.shape[:2]} (register depth to colour)"
        )


@dataclass
class FrameSource:
    """A reader plus the bridge's options; iterating yields `Frame` messages with a running seq."""

    reader: Reader
    options: SourceOptions = field(default_factory=SourceOptions)
    spec: str = ""
    seq: int = 0  # next seq to hand out
    bad_frames: int = 0  # frames that could not be read (corrupt or missing files): skipped
    last_bad: str = ""

    @property
    def fps(self) -> float:
        """The native rate after temporal downsampling."""
        return self.reader.fps / self.options.stride

    def __len__(self) -> int:
        """Frames in one pass (0 when unknown, e.g. a live camera)."""
        n = len(self.reader)
        if not n:
            return 0
        o = self.options
        per = self.reader.count(o.start, o.stop, o.stride)
        return min(per, o.max_frames) if o.max_frames else per

    def raw_frames(self) -> Iterator[RawFrame]:
        o = self.options
        count = 0
        while True:
            got = 0
            for raw in self.reader.frames(o.start, o.stop, o.stride):
                if o.max_frames is not None and count >= o.max_frames:
                    return
                where = f"{self.spec or self.reader.name} frame {raw.index}"
                try:
                    if isinstance(raw, BadFrame):
                        raise SourceError(raw.reason)
                    _check_raw(raw, where)
                except SourceError as e:  # skipped and counted; the stream goes on
                    self.bad_frames += 1
                    self.last_bad = f"{where}: {e}"
                    log.warning("skipping %s", self.last_bad)
                    continue
                yield resize_frame(raw, o.resize)
                count += 1
                got += 1
            if not o.loop or got == 0 or self.reader.live:
                return

    def to_frame(self, raw: RawFrame, stamp: float | None = None) -> Frame:
        k = raw.intrinsics
        frame = Frame(
            camera_id=self.options.camera_id,
            seq=self.seq,
            intrinsics=CameraIntrinsics(width=k.width, height=k.height, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy),
            depth_scale=raw.depth_scale,
            pose=None if raw.pose is None else np.asarray(raw.pose, dtype=float).tolist(),
            color=raw.color,
            depth=raw.depth,
            video=raw.video,
            frame_index=raw.index,
            source=self.spec,
            **({"stamp": stamp} if stamp is not None else {}),
        )
        self.seq += 1
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for raw in self.raw_frames():
            yield self.to_frame(raw)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_source(spec: str, options: SourceOptions | None = None, **kw: Any) -> FrameSource:
    """Open a source spec (``folder:PATH``, ``tum:PATH``, ``shared:NAME``, ``synthetic``, ``realsense``, ...)
    as an iterable of `Frame`s. Keyword arguments are `SourceOptions` fields (camera_id, loop, stride...)."""
    opts = replace(options, **kw) if options is not None else SourceOptions(**kw)
    return FrameSource(make_reader(spec), opts, spec)


def replay(spec: str, **kw: Any) -> Iterator[Frame]:
    """Frames of a source, in-process (the demo and tests use this instead of a bridge process)."""
    with open_source(spec, **kw) as src:
        yield from src
