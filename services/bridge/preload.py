"""Frames read once into memory, then served from there: a benchmark or a soak test measures the pipeline,
not the disk or the PNG decoder (``bridge run --set preload=true``)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

from services.bridge.core import FrameSource, RawFrame, Reader, SourceError, SourceOptions

MAX_PRELOAD_BYTES = 4 * 1024**3  # a whole video in memory is the point; a dataset that does not fit is not


class PreloadedReader(Reader):
    """One pass of another source's frames (after its start/stop/stride/resize), held in memory."""

    name = "preloaded"

    def __init__(self, frames: list[RawFrame], fps: float, inner: str):
        if not frames:
            raise SourceError(f"preload: {inner} gave no frames")
        self.cached, self.fps, self.name = frames, fps, f"preloaded:{inner}"

    def __len__(self) -> int:
        return len(self.cached)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        yield from self.cached[start:stop:stride]


def preload(source: FrameSource) -> FrameSource:
    """The same stream as `source` (looping, max_frames and seq included), decoded once up front."""
    if source.reader.live:
        raise SourceError(
            f"preload: {source.spec or source.reader.name} is a live camera; nothing to preload"
        )
    one_pass = replace(source.options, loop=False)
    frames: list[RawFrame] = []
    total = 0
    for raw in FrameSource(source.reader, one_pass, source.spec).raw_frames():
        total += raw.color.nbytes + raw.depth.nbytes
        if total > MAX_PRELOAD_BYTES:
            raise SourceError(
                f"preload: over {MAX_PRELOAD_BYTES >> 30} GiB of frames; use stop= or max_frames="
            )
        frames.append(raw)
    fps = source.fps
    source.close()
    # the cached frames are already cut and resized: serve them as they are, keep loop and max_frames
    served = SourceOptions(
        camera_id=source.options.camera_id, loop=source.options.loop, max_frames=source.options.max_frames
    )
    return FrameSource(PreloadedReader(frames, fps, source.spec or source.reader.name), served, source.spec)
