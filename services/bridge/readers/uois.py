"""`uois:PATH`: the realsense-tabletop sample layout (NNNNNN-color.png, NNNNNN-depth.png in mm)."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

from common.dataset import Intrinsics
from services.bridge.readers.base import (
    MM,
    READ_ERRORS,
    SAMPLE_FPS,
    BadFrame,
    RawFrame,
    Reader,
    SourceError,
    indices,
    read_color,
    read_depth,
)

KIND = "uois"


class UoisSampleReader(Reader):
    """The realsense-tabletop layout: NNNNNN-color.png + NNNNNN-depth.png (mm), camera_params.json."""

    name = "uois"
    fps = SAMPLE_FPS

    def __init__(self, path: str | Path):
        self.root = Path(path)
        params = self.root / "camera_params.json"
        if not params.is_file():
            raise SourceError(f"uois: {self.root} has no camera_params.json")
        p = json.loads(params.read_text())
        try:
            self.intrinsics = Intrinsics(
                int(p["img_width"]), int(p["img_height"]), p["fx"], p["fy"], p["x_offset"], p["y_offset"]
            )
        except KeyError as e:
            raise SourceError(f"uois: {params}: missing field {e}") from None
        self.ids = sorted(
            m.group(1) for f in self.root.iterdir() if (m := re.match(r"^(\d+)-color\.png$", f.name))
        )
        if not self.ids:
            raise SourceError(f"uois: {self.root} has no NNNNNN-color.png files")

    def __len__(self) -> int:
        return len(self.ids)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame | BadFrame]:
        for i in indices(len(self.ids), start, stop, stride):
            fid = self.ids[i]
            try:
                color = read_color(self.root / f"{fid}-color.png")
                depth = read_depth(self.root / f"{fid}-depth.png")
            except READ_ERRORS as e:
                yield BadFrame(i, f"{self.root.name}/{fid}", str(e))
                continue
            yield RawFrame(i, color, depth, self.intrinsics, MM, None, f"{self.root.name}/{fid}")


def from_spec(arg: str, variant: str = "") -> Reader:
    return UoisSampleReader(arg)
