"""Frame readers of the sensor bridge, one module per source kind, all behind `base.Reader`.

A source spec is ``KIND:ARG`` (see `make_reader`):

=========================  =================================================================================
``folder:PATH``            a weaksight video folder (common/dataset.py) or a dataset folder holding many
``tum:PATH``               a TUM RGB-D sequence (rgb.txt, depth.txt, optional groundtruth.txt; depth / 5000)
``uois:PATH``              the realsense-tabletop sample layout (NNNNNN-color.png, NNNNNN-depth.png, mm)
``cleargrasp:PATH[#v]``    the d435-transparent sample layout (ID-<v>-rgb.jpg, ID-<v>-depth-mm.png), v =
                           transparent (default), opaque or all
``shared:NAME[#v]``        one of the real samples in ../shared/data/ by folder name, with its own reader
``synthetic[:k=v,...]``    the synthetic world (synth), e.g. ``synthetic:frames=20,seed=3,split=test``
``realsense[:SERIAL]``     a live camera through open3d's RealSense support
``rsbag:PATH``             a RealSense .bag recording through open3d
=========================  =================================================================================

A bare path is sniffed: a video/dataset folder, a TUM sequence, or one of the sample layouts. A new kind is a
module with `KIND` and `from_spec(arg, variant) -> Reader`, listed in `_MODULES`.
The still-sample layouts (`uois`, `cleargrasp`) share their folder reading (samples.py) and say only
where their files are.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from common.dataset import find_videos
from services.bridge.readers import bag, cleargrasp, folder, realsense, shared_data, synthetic, tum, uois
from services.bridge.readers.base import RawFrame, Reader, SourceError

_MODULES = (folder, tum, uois, cleargrasp, shared_data, synthetic, realsense, bag)
OPENERS: dict[str, Callable[[str, str], Reader]] = {m.KIND: m.from_spec for m in _MODULES}
SOURCE_KINDS = tuple(OPENERS)
BARE_KINDS = ("synthetic", "realsense")  # kinds that need no ':ARG'

__all__ = ["SOURCE_KINDS", "RawFrame", "Reader", "SourceError", "make_reader", "sniff_reader"]


def sniff_reader(path: Path, variant: str = "") -> Reader:
    """The reader for a folder, by its layout."""
    if not path.exists():
        raise SourceError(f"source: {path} does not exist")
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return tum.TumReader(path)
    if (path / "camera_params.json").is_file():
        return uois.UoisSampleReader(path)
    if (path / "camera_intrinsics.yaml").is_file():
        return cleargrasp.ClearGraspSampleReader(path, variant or "transparent")
    if path.is_file() and path.suffix == ".bag":
        return bag.RSBagReader(path)
    if path.is_dir() and find_videos(path):
        return folder.VideoFolderReader(path)
    raise SourceError(
        f"source: {path} has no layout the bridge knows (weaksight video folder, TUM rgb.txt/depth.txt, "
        "camera_params.json samples, camera_intrinsics.yaml samples)"
    )


def make_reader(spec: str) -> Reader:
    """The reader for a source spec (``KIND:ARG[#variant]``, or a bare path to sniff)."""
    kind, sep, arg = spec.partition(":")
    if not sep and kind not in BARE_KINDS:
        return sniff_reader(Path(spec))
    arg, _, variant = arg.partition("#")
    opener = OPENERS.get(kind)
    if opener is None:
        raise SourceError(
            f"source: unknown kind {kind!r} in {spec!r}; known: {', '.join(SOURCE_KINDS)} (KIND:ARG)"
        )
    return opener(arg, variant)
