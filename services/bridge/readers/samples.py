"""What the still-sample layouts (`uois`, `cleargrasp`) share: a folder of colour/depth image pairs in
millimetres, one camera file with the intrinsics, and the reading loop. A layout says only where its files
are: how its camera file reads and which pairs it holds."""

from __future__ import annotations

import re
from abc import abstractmethod
from collections.abc import Iterator, Mapping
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


class SampleFolderReader(Reader):
    """Frames of one folder of still samples, in `self.samples` order (set by the layout's __init__)."""

    fps = SAMPLE_FPS
    root: Path
    intrinsics: Intrinsics
    samples: list[str]  # names of the samples: each frame's video is '<folder>/<name>'

    @abstractmethod
    def files(self, sample: str) -> tuple[Path, Path]:
        """(colour image, depth image in mm) of one sample."""

    def __len__(self) -> int:
        return len(self.samples)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame | BadFrame]:
        for i in indices(len(self.samples), start, stop, stride):
            name = self.samples[i]
            video = f"{self.root.name}/{name}"
            color_path, depth_path = self.files(name)
            try:
                color, depth = read_color(color_path), read_depth(depth_path)
            except READ_ERRORS as e:
                yield BadFrame(i, video, str(e))
                continue
            yield RawFrame(i, color, depth, self.intrinsics, MM, None, video)


def camera_file(root: Path, name: str, kind: str) -> Path:
    """The layout's camera file in `root`, or a SourceError naming the layout."""
    path = root / name
    if not path.is_file():
        raise SourceError(f"{kind}: {root} has no {name}")
    return path


def intrinsics_from(values: Mapping[str, Any], fields: tuple[str, ...], path: Path, kind: str) -> Intrinsics:
    """Intrinsics from a camera file's values; `fields` names (width, height, fx, fy, cx, cy) in that file."""
    try:
        w, h, fx, fy, cx, cy = (values[f] for f in fields)
    except KeyError as e:
        raise SourceError(f"{kind}: {path}: missing field {e}") from None
    return Intrinsics(int(w), int(h), fx, fy, cx, cy)


def matching_ids(root: Path, pattern: str) -> list[str]:
    """Sorted distinct first groups of `pattern` over the file names in `root`."""
    return sorted({m.group(1) for f in root.iterdir() if (m := re.match(pattern, f.name))})
