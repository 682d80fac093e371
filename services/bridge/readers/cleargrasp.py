"""`cleargrasp:PATH[#variant]`: the d435-transparent sample layout (ID-<v>-rgb.jpg, ID-<v>-depth-mm.png)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.bridge.readers.base import Reader, SourceError
from services.bridge.readers.samples import SampleFolderReader, camera_file, intrinsics_from, matching_ids

KIND = "cleargrasp"
CAMERA_FIELDS = ("xres", "yres", "fx", "fy", "cx", "cy")  # in camera_intrinsics.yaml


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


class ClearGraspSampleReader(SampleFolderReader):
    """The d435-transparent layout: ID-<variant>-rgb.jpg + ID-<variant>-depth-mm.png, camera_intrinsics.yaml.

    variant: 'transparent' (raw sensor depth with holes on the glass), 'opaque' (replicas, good depth) or
    'all' (each scene twice: transparent then opaque)."""

    name = "cleargrasp"
    VARIANTS = ("transparent", "opaque")

    def __init__(self, path: str | Path, variant: str = "transparent"):
        self.root = Path(path)
        if variant not in (*self.VARIANTS, "all"):
            raise SourceError(f"cleargrasp: variant {variant!r} is not one of transparent, opaque, all")
        ypath = camera_file(self.root, "camera_intrinsics.yaml", KIND)
        self.intrinsics = intrinsics_from(_read_simple_yaml(ypath), CAMERA_FIELDS, ypath, KIND)
        variants = self.VARIANTS if variant == "all" else (variant,)
        ids = matching_ids(self.root, r"^(\d+)-\w+-rgb\.jpg$")
        # a sample is '<id>-<variant>', the prefix of both its files
        self.samples = [
            f"{i}-{v}" for i in ids for v in variants if (self.root / f"{i}-{v}-rgb.jpg").is_file()
        ]
        if not self.samples:
            raise SourceError(f"cleargrasp: {self.root} has no ID-{variant}-rgb.jpg files")

    def files(self, sample: str) -> tuple[Path, Path]:
        return self.root / f"{sample}-rgb.jpg", self.root / f"{sample}-depth-mm.png"


def from_spec(arg: str, variant: str = "") -> Reader:
    return ClearGraspSampleReader(arg, variant or "transparent")
