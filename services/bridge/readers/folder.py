"""`folder:PATH`: a weaksight video folder (common/dataset.py), or a dataset folder holding many."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from common.dataset import VideoReader, find_videos
from services.bridge.readers.base import READ_ERRORS, BadFrame, RawFrame, Reader, SourceError, indices

KIND = "folder"


class VideoFolderReader(Reader):
    """A weaksight video folder, or a dataset folder: every video under it, one after another."""

    name = "folder"

    def __init__(self, path: str | Path):
        self.root = Path(path)
        if not self.root.is_dir():
            raise SourceError(f"folder: {self.root} is not a directory")
        self.videos = find_videos(self.root)
        if not self.videos:
            raise SourceError(f"folder: no video folders (intrinsics.json + color/) under {self.root}")
        self.readers = [VideoReader(v) for v in self.videos]
        self.fps = float(self.readers[0].manifest.fps or 5.0)

    def __len__(self) -> int:
        return sum(len(r) for r in self.readers)

    def count(self, start: int, stop: int | None, stride: int) -> int:
        return sum(len(indices(len(r), start, stop, stride)) for r in self.readers)

    def _video_id(self, video: Path) -> str:
        rel = video.relative_to(self.root).as_posix() if video != self.root else ""
        return rel or video.name

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame | BadFrame]:
        for video, reader in zip(self.videos, self.readers, strict=True):
            scale = float(reader.manifest.depth_scale)
            for i in indices(len(reader), start, stop, stride):
                try:
                    vf = reader[i]
                except READ_ERRORS as e:  # one corrupt file must not end the recording: skipped, counted
                    yield BadFrame(i, self._video_id(video), str(e))
                    continue
                yield RawFrame(
                    i, vf.color, vf.depth, reader.intrinsics, scale, vf.pose, self._video_id(video)
                )


def from_spec(arg: str, variant: str = "") -> Reader:
    return VideoFolderReader(arg)
