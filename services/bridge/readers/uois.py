"""`uois:PATH`: the realsense-tabletop sample layout (NNNNNN-color.png, NNNNNN-depth.png in mm)."""

from __future__ import annotations

import json
from pathlib import Path

from services.bridge.readers.base import Reader, SourceError
from services.bridge.readers.samples import SampleFolderReader, camera_file, intrinsics_from, matching_ids

KIND = "uois"
CAMERA_FIELDS = ("img_width", "img_height", "fx", "fy", "x_offset", "y_offset")  # in camera_params.json


class UoisSampleReader(SampleFolderReader):
    """The realsense-tabletop layout: NNNNNN-color.png + NNNNNN-depth.png (mm), camera_params.json."""

    name = "uois"

    def __init__(self, path: str | Path):
        self.root = Path(path)
        params = camera_file(self.root, "camera_params.json", KIND)
        self.intrinsics = intrinsics_from(json.loads(params.read_text()), CAMERA_FIELDS, params, KIND)
        self.samples = matching_ids(self.root, r"^(\d+)-color\.png$")
        if not self.samples:
            raise SourceError(f"uois: {self.root} has no NNNNNN-color.png files")

    def files(self, sample: str) -> tuple[Path, Path]:
        return self.root / f"{sample}-color.png", self.root / f"{sample}-depth.png"


def from_spec(arg: str, variant: str = "") -> Reader:
    return UoisSampleReader(arg)
