"""`cleargrasp:PATH[#variant]`: the d435-transparent sample layout (ID-<v>-rgb.jpg, ID-<v>-depth-mm.png)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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

KIND = "cleargrasp"


def _read_simple_yaml(path: Path) -> dict[str, Any]:
    """`key: value  # comment` lines: enough for camera_intrinsics.yaml, without a YAML dependency."""
    out: dict[str, Any] = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if ":" not in line:
            continue
        k, v = (s.strip() for s in line.split(":", 1))
        v = v.strip("'\"")
        try:
            out[k] = float(v)
        except ValueError:
            out[k] = v
    return out


class ClearGraspSampleReader(Reader):
    """The d435-transparent layout: ID-<variant>-rgb.jpg + ID-<variant>-depth-mm.png, camera_intrinsics.yaml.

    variant: 'transparent' (raw sensor depth with holes on the glass), 'opaque' (replicas, good depth) or
    'all' (each scene twice: transparent then opaque)."""

    name = "cleargrasp"
    fps = SAMPLE_FPS
    VARIANTS = ("transparent", "opaque")

    def __init__(self, path: str | Path, variant: str = "transparent"):
        self.root = Path(path)
        if variant not in (*self.VARIANTS, "all"):
            raise SourceError(f"cleargrasp: variant {variant!r} is not one of transparent, opaque, all")
        ypath = self.root / "camera_intrinsics.yaml"
        if not ypath.is_file():
            raise SourceError(f"cleargrasp: {self.root} has no camera_intrinsics.yaml")
        y = _read_simple_yaml(ypath)
        try:
            self.intrinsics = Intrinsics(int(y["xres"]), int(y["yres"]), y["fx"], y["fy"], y["cx"], y["cy"])
        except KeyError as e:
            raise SourceError(f"cleargrasp: {ypath}: missing field {e}") from None
        variants = self.VARIANTS if variant == "all" else (variant,)
        ids = sorted(
            {m.group(1) for f in self.root.iterdir() if (m := re.match(r"^(\d+)-\w+-rgb\.jpg$", f.name))}
        )
        self.items = [(i, v) for i in ids for v in variants if (self.root / f"{i}-{v}-rgb.jpg").is_file()]
        if not self.items:
            raise SourceError(f"cleargrasp: {self.root} has no ID-{variant}-rgb.jpg files")

    def __len__(self) -> int:
        return len(self.items)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame | BadFrame]:
        for i in indices(len(self.items), start, stop, stride):
            sid, v = self.items[i]
            try:
                color = read_color(self.root / f"{sid}-{v}-rgb.jpg")
                depth = read_depth(self.root / f"{sid}-{v}-depth-mm.png")
            except READ_ERRORS as e:
                yield BadFrame(i, f"{self.root.name}/{sid}-{v}", str(e))
                continue
            yield RawFrame(i, color, depth, self.intrinsics, MM, None, f"{self.root.name}/{sid}-{v}")


def from_spec(arg: str, variant: str = "") -> Reader:
    return ClearGraspSampleReader(arg, variant or "transparent")
