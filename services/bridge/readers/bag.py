"""`rsbag:PATH`: a RealSense .bag recording through open3d."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from services.bridge.readers.base import RawFrame, Reader, SourceError
from services.bridge.readers.realsense import REALSENSE_FPS, o3d_images, o3d_metadata

KIND = "rsbag"


class RSBagReader(Reader):
    """A RealSense .bag recording through open3d (`open3d.t.io.RSBagReader`)."""

    name = "rsbag"

    def __init__(self, path: str | Path):
        import open3d as o3d

        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"rsbag: {self.path} does not exist")
        self.bag = o3d.t.io.RSBagReader()
        if not self.bag.open(str(self.path)):
            raise SourceError(f"rsbag: open3d could not open {self.path}")
        self.intrinsics, self.depth_scale, self.fps = o3d_metadata(self.bag.metadata, REALSENSE_FPS)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        self.bag.seek_timestamp(0)
        i = 0
        while not self.bag.is_eof() and (stop is None or i < stop):
            im = self.bag.next_frame()
            if i >= start and (i - start) % stride == 0 and not im.is_empty():
                color, depth = o3d_images(im)
                yield RawFrame(i, color, depth, self.intrinsics, self.depth_scale, None, self.path.stem)
            i += 1

    def close(self) -> None:
        self.bag.close()


def from_spec(arg: str, variant: str = "") -> Reader:
    return RSBagReader(arg)
