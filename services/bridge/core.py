"""Frame sources of the sensor bridge: pure Python/numpy/OpenCV, no zenoh.

A source spec is ``KIND:ARG`` (see `open_source`):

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

A bare path is sniffed: a video/dataset folder, a TUM sequence, or one of the sample layouts.

Every source yields `RawFrame`s; `FrameSource` applies the common options (start/stop, stride, resize,
max frames, loop) and turns them into `Frame` messages with a running `seq`.
"""

from __future__ import annotations

import json
import math
import os
import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.dataset import Intrinsics, VideoReader, find_videos
from common.messages import CameraIntrinsics, Frame

TUM_DEPTH_SCALE = 1.0 / 5000.0  # TUM RGB-D: 16-bit PNG, 5000 units per metre
TUM_MAX_DT_S = 0.02  # TUM's associate.py default: colour/depth pairs at most 20 ms apart
TUM_FPS = 30.0
# calibrated colour intrinsics per TUM camera (vision.in.tum.de/data/datasets/rgbd-dataset/file_formats)
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # the ROS default TUM recommends for unknown cameras
MM = 0.001  # depth scale of the real samples: millimetres
SAMPLE_FPS = 1.0  # still frames, not videos: replay them slowly by default
REALSENSE_FPS = 30.0


class SourceError(ValueError):
    """A source that cannot be opened or read; the text names the source and what is wrong."""


@dataclass
class RawFrame:
    """One frame as a source reads it, before the bridge's options are applied."""

    index: int  # index within its video
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) uint16 in units of depth_scale
    intrinsics: Intrinsics
    depth_scale: float
    pose: np.ndarray | None = None  # (4, 4) camera-to-world
    video: str = ""
    stamp: float | None = None  # capture time when the source knows it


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


# --------------------------------------------------------------------------------------------------
# Readers: each knows one layout and yields RawFrames
# --------------------------------------------------------------------------------------------------


class Reader(ABC):
    """One recorded or live stream of RawFrames."""

    name: str = "reader"
    fps: float = 5.0  # native rate: what the bridge replays at unless told otherwise
    live: bool = False  # a live camera cannot be rewound (loop, start are frame counts)

    @abstractmethod
    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        """Frames start, start + stride, ... below stop (per video). Called again for every loop."""

    def __len__(self) -> int:
        return 0

    def close(self) -> None:  # noqa: B027 - most readers hold nothing open
        pass


def _imread(path: Path, flags: int, what: str) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise SourceError(f"{what}: could not read image {path}")
    return img


def _read_color(path: Path) -> np.ndarray:
    img = _imread(path, cv2.IMREAD_COLOR, "color")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_depth(path: Path) -> np.ndarray:
    img = _imread(path, cv2.IMREAD_UNCHANGED, "depth")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise SourceError(f"depth: {path} is {img.dtype} {img.shape}, expected a 16-bit single-channel PNG")
    return img


def _indices(n: int, start: int, stop: int | None, stride: int) -> range:
    return range(start, n if stop is None else min(stop, n), stride)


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

    def _video_id(self, video: Path) -> str:
        rel = video.relative_to(self.root).as_posix() if video != self.root else ""
        return rel or video.name

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        for video, reader in zip(self.videos, self.readers, strict=True):
            scale = float(reader.manifest.depth_scale)
            for i in _indices(len(reader), start, stop, stride):
                vf = reader[i]
                yield RawFrame(
                    i, vf.color, vf.depth, reader.intrinsics, scale, vf.pose, self._video_id(video)
                )


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise SourceError(f"tum: {path}:{n}: expected 'timestamp filename', got {line!r}") from None
    return out


def _read_tum_poses(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    stamps, poses = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 8 or line.startswith("#"):
            continue
        t, tx, ty, tz, qx, qy, qz, qw = map(float, parts)
        stamps.append(t)
        poses.append(_pose_from_quaternion((tx, ty, tz), (qx, qy, qz, qw)))
    return np.asarray(stamps), poses


def _pose_from_quaternion(t: tuple[float, float, float], q: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = np.asarray(q) / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _nearest(stamps: np.ndarray, t: float, max_dt: float) -> int | None:
    if len(stamps) == 0:
        return None
    j = int(np.searchsorted(stamps, t))
    best = min((k for k in (j - 1, j) if 0 <= k < len(stamps)), key=lambda k: abs(stamps[k] - t))
    return best if abs(stamps[best] - t) <= max_dt else None


class TumReader(Reader):
    """TUM RGB-D: rgb.txt and depth.txt matched by nearest timestamp (within 20 ms); groundtruth.txt poses.

    Intrinsics: intrinsics.json beside rgb.txt if present, else the calibrated values of the freiburg camera
    named in the folder name, else TUM's default 525/525/319.5/239.5."""

    name = "tum"
    fps = TUM_FPS

    def __init__(self, path: str | Path, max_dt_s: float = TUM_MAX_DT_S):
        self.root = Path(path)
        for f in ("rgb.txt", "depth.txt"):
            if not (self.root / f).is_file():
                raise SourceError(f"tum: {self.root} has no {f} (not a TUM RGB-D sequence)")
        rgb = _read_tum_list(self.root / "rgb.txt")
        depth = _read_tum_list(self.root / "depth.txt")
        if not rgb or not depth:
            raise SourceError(f"tum: {self.root}: rgb.txt or depth.txt lists no images")
        dstamps = np.asarray([t for t, _ in depth])
        order = np.argsort(dstamps)
        dstamps, depth = dstamps[order], [depth[i] for i in order]
        self.pairs: list[tuple[float, str, str]] = []
        for t, name in sorted(rgb):
            j = _nearest(dstamps, t, max_dt_s)
            if j is not None:
                self.pairs.append((t, name, depth[j][1]))
        if not self.pairs:
            raise SourceError(f"tum: {self.root}: no colour/depth pair within {max_dt_s * 1000:.0f} ms")
        gt = self.root / "groundtruth.txt"
        self.pose_stamps, self.poses = _read_tum_poses(gt) if gt.is_file() else (np.zeros(0), [])
        h, w = _read_depth(self.root / self.pairs[0][2]).shape
        self.intrinsics = self._intrinsics(w, h)

    def _intrinsics(self, w: int, h: int) -> Intrinsics:
        custom = self.root / "intrinsics.json"
        if custom.is_file():
            return Intrinsics(**json.loads(custom.read_text()))
        fx, fy, cx, cy = next(
            (v for k, v in TUM_INTRINSICS.items() if k in self.root.name.lower()), TUM_DEFAULT_INTRINSICS
        )
        return Intrinsics(w, h, fx, fy, cx, cy)

    def __len__(self) -> int:
        return len(self.pairs)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        for i in _indices(len(self.pairs), start, stop, stride):
            t, cname, dname = self.pairs[i]
            j = _nearest(self.pose_stamps, t, TUM_MAX_DT_S)
            pose = self.poses[j] if j is not None else None
            color = _read_color(self.root / cname)
            depth = _read_depth(self.root / dname)
            yield RawFrame(i, color, depth, self.intrinsics, TUM_DEPTH_SCALE, pose, self.root.name, stamp=t)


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

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        for i in _indices(len(self.ids), start, stop, stride):
            fid = self.ids[i]
            color = _read_color(self.root / f"{fid}-color.png")
            depth = _read_depth(self.root / f"{fid}-depth.png")
            yield RawFrame(i, color, depth, self.intrinsics, MM, None, f"{self.root.name}/{fid}")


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

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        for i in _indices(len(self.items), start, stop, stride):
            sid, v = self.items[i]
            color = _read_color(self.root / f"{sid}-{v}-rgb.jpg")
            depth = _read_depth(self.root / f"{sid}-{v}-depth-mm.png")
            yield RawFrame(i, color, depth, self.intrinsics, MM, None, f"{self.root.name}/{sid}-{v}")


@dataclass
class SynthOptions:
    """`synthetic:k=v,...` options (names as synth.iter_video_frames, `objects` = num_objects)."""

    frames: int = 20
    seed: int = 0
    split: str = "train"
    objects: int = 6
    width: int = 960
    height: int = 540
    noise: bool = True
    categories: list[str] | None = None


def _parse_kv(text: str, what: str) -> dict[str, str]:
    out = {}
    for part in filter(None, text.split(",")):
        k, sep, v = part.partition("=")
        if not sep:
            raise SourceError(f"{what}: option {part!r} must look like key=value")
        out[k.strip()] = v.strip()
    return out


def parse_synth_options(text: str) -> SynthOptions:
    opts = SynthOptions()
    for k, v in _parse_kv(text, "synthetic").items():
        if k not in SynthOptions.__dataclass_fields__:
            raise SourceError(
                f"synthetic: unknown option {k!r}; known: {', '.join(SynthOptions.__dataclass_fields__)}"
            )
        try:
            if k == "categories":
                opts.categories = [c for c in v.split("+") if c]
            elif k == "split":
                opts.split = v
            elif k == "noise":
                opts.noise = v.lower() in ("1", "true", "yes", "on")
            else:
                setattr(opts, k, int(v))
        except ValueError:
            raise SourceError(f"synthetic: option {k}={v!r} is not an integer") from None
    return opts


class SyntheticReader(Reader):
    """The synthetic world's table-top video (synth), rendered lazily and cached for loops.

    Rendering a 540x960 frame costs ~0.3 s, so a replay faster than that only reaches full rate on later
    loops; the cache holds at most `frames` frames (~2.6 MB each)."""

    name = "synthetic"

    def __init__(self, options: SynthOptions | None = None):
        self.options = o = options or SynthOptions()
        self.depth_scale = MM
        try:
            from synth import iter_video_frames
        except ImportError:  # the synthetic-world package is optional at this layer
            self.intrinsics, self.fps, self._iter = _tabletop_fallback(o)
            self.video = f"tabletop-{o.seed}"
        else:
            try:
                K, manifest, it = iter_video_frames(
                    split=o.split,
                    categories=o.categories,
                    num_objects=o.objects,
                    num_frames=o.frames,
                    seed=o.seed,
                    width=o.width,
                    height=o.height,
                    noise=o.noise,
                )
            except ValueError as e:
                raise SourceError(f"synthetic: {e}") from None
            self.intrinsics, self.fps, self._iter = K, float(manifest.fps), it
            self.depth_scale = float(manifest.depth_scale)
            self.video = manifest.camera_id
        self._cache: list[RawFrame] = []

    def __len__(self) -> int:
        return self.options.frames

    def _get(self, i: int) -> RawFrame:
        while len(self._cache) <= i:
            vf = next(self._iter)
            self._cache.append(
                RawFrame(vf.index, vf.color, vf.depth, self.intrinsics, self.depth_scale, vf.pose, self.video)
            )
        return self._cache[i]

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        for i in _indices(self.options.frames, start, stop, stride):
            yield self._get(i)


def _tabletop_fallback(o: SynthOptions) -> tuple[Intrinsics, float, Iterator[Any]]:
    """A tiny built-in table-top (a tilted plane and a few boxes) for when synth is not installed."""
    from common.dataset import VideoFrame

    w, h = o.width, o.height
    f = 0.56 * w  # about the Kinect v2 colour camera's field of view
    K = Intrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    rng = np.random.default_rng(o.seed)
    boxes = [
        (rng.uniform(0.15, 0.85) * w, rng.uniform(0.3, 0.8) * h, rng.uniform(0.05, 0.12) * w)
        for _ in range(4)
    ]
    colours = rng.integers(40, 230, size=(len(boxes), 3))

    def frames() -> Iterator[VideoFrame]:
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        for i in range(o.frames):
            shift = 4.0 * i  # the camera pans a little per frame
            table = 1.0 + 0.6 * (1.0 - v / h)  # a plane seen from above at an angle: far at the top
            depth = table.copy()
            color = np.dstack([160 + 20 * np.sin(u / 40.0), 130 + 0 * u, 100 + 0 * u]).astype(np.float32)
            for (bx, by, s), c in zip(boxes, colours, strict=True):
                m = (np.abs(u - bx - shift) < s / 2) & (np.abs(v - by) < s / 2)
                depth[m] -= 0.08
                color[m] = c
            if o.noise:
                depth += rng.normal(0, 0.002, depth.shape).astype(np.float32)
            yield VideoFrame(
                index=i, color=np.clip(color, 0, 255).astype(np.uint8), depth=(depth / MM).astype(np.uint16)
            )

    return K, 5.0, frames()


class RealSenseReader(Reader):
    """A live Intel RealSense camera through open3d (`open3d.t.io.RealSenseSensor`), depth aligned to colour."""

    name = "realsense"
    live = True

    def __init__(self, serial: str = "", config_json: str | None = None):
        try:
            import open3d as o3d
        except Exception as e:  # open3d needs libusb-1.0 to import
            raise SourceError(f"realsense: open3d is not usable here ({type(e).__name__}: {e})") from None
        tio = o3d.t.io
        if not hasattr(tio, "RealSenseSensor"):
            raise SourceError(
                "realsense: this open3d build has no RealSense support (open3d.t.io.RealSenseSensor)"
            )
        devices = tio.RealSenseSensor.enumerate_devices()
        if not devices:
            raise SourceError(
                "realsense: no RealSense camera is attached (open3d found no device); "
                "plug one in, or replay a recording with --source folder:PATH / rsbag:PATH / synthetic"
            )
        serials = [getattr(d, "serial", "") for d in devices]
        if serial and serial not in serials:
            raise SourceError(f"realsense: no camera with serial {serial!r}; attached: {', '.join(serials)}")
        cfg: dict[str, str] = json.loads(Path(config_json).read_text()) if config_json else {}
        if serial:
            cfg["serial"] = serial
        cfg.setdefault("color_format", "RS2_FORMAT_RGB8")
        cfg.setdefault("depth_format", "RS2_FORMAT_Z16")
        self.sensor = tio.RealSenseSensor()
        self.sensor.init_sensor(tio.RealSenseSensorConfig(cfg), 0, "")
        self.sensor.start_capture(False)
        md = self.sensor.get_metadata()
        self.intrinsics, self.depth_scale, self.fps = _o3d_metadata(md, REALSENSE_FPS)
        self.video = f"realsense-{serial or serials[0]}"

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        i = 0
        while stop is None or i < stop:
            im = self.sensor.capture_frame(True, True)  # wait, align depth to colour
            if i >= start and (i - start) % stride == 0:
                color, depth = _o3d_images(im)
                yield RawFrame(i, color, depth, self.intrinsics, self.depth_scale, None, self.video)
            i += 1

    def close(self) -> None:
        try:
            self.sensor.stop_capture()
        except Exception:
            pass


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
        self.intrinsics, self.depth_scale, self.fps = _o3d_metadata(self.bag.metadata, REALSENSE_FPS)

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        self.bag.seek_timestamp(0)
        i = 0
        while not self.bag.is_eof() and (stop is None or i < stop):
            im = self.bag.next_frame()
            if i >= start and (i - start) % stride == 0 and not im.is_empty():
                color, depth = _o3d_images(im)
                yield RawFrame(i, color, depth, self.intrinsics, self.depth_scale, None, self.path.stem)
            i += 1

    def close(self) -> None:
        self.bag.close()


def _o3d_metadata(md: Any, default_fps: float) -> tuple[Intrinsics, float, float]:
    k = np.asarray(md.intrinsics.intrinsic_matrix)
    intr = Intrinsics(
        int(md.width), int(md.height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    )
    units_per_metre = float(md.depth_scale) or 1000.0  # open3d stores units per metre (1000 for Z16 in mm)
    return intr, 1.0 / units_per_metre, float(getattr(md, "fps", 0) or default_fps)


def _o3d_images(im: Any) -> tuple[np.ndarray, np.ndarray]:
    color = np.ascontiguousarray(np.asarray(im.color.to_legacy()))
    depth = np.ascontiguousarray(np.asarray(im.depth.to_legacy()))
    if color.ndim == 3 and color.shape[2] == 4:
        color = color[..., :3]
    if depth.ndim == 3:
        depth = depth[..., 0]
    return color.astype(np.uint8, copy=False), depth.astype(np.uint16, copy=False)


# --------------------------------------------------------------------------------------------------
# The source: options applied, Frame messages out
# --------------------------------------------------------------------------------------------------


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
        per = (
            len(_indices(n, o.start, o.stop, o.stride))
            if not isinstance(self.reader, VideoFolderReader)
            else sum(len(_indices(len(r), o.start, o.stop, o.stride)) for r in self.reader.readers)
        )
        return min(per, o.max_frames) if o.max_frames else per

    def raw_frames(self) -> Iterator[RawFrame]:
        o = self.options
        count = 0
        while True:
            got = 0
            for raw in self.reader.frames(o.start, o.stop, o.stride):
                if o.max_frames is not None and count >= o.max_frames:
                    return
                _check_raw(raw, f"{self.spec or self.reader.name} frame {raw.index}")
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


SOURCE_KINDS = ("folder", "tum", "uois", "cleargrasp", "shared", "synthetic", "realsense", "rsbag")


def shared_data_dir() -> Path:
    """The real samples: $WEAKSIGHT_SHARED_DATA, else ../shared/data beside the project root."""
    env = os.environ.get("WEAKSIGHT_SHARED_DATA")
    if env:
        return Path(env)
    root = Path(__file__).resolve().parents[2]
    return root.parent / "shared" / "data"


def sniff_reader(path: Path, variant: str = "") -> Reader:
    """The reader for a folder, by its layout."""
    if not path.exists():
        raise SourceError(f"source: {path} does not exist")
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return TumReader(path)
    if (path / "camera_params.json").is_file():
        return UoisSampleReader(path)
    if (path / "camera_intrinsics.yaml").is_file():
        return ClearGraspSampleReader(path, variant or "transparent")
    if path.is_file() and path.suffix == ".bag":
        return RSBagReader(path)
    if path.is_dir() and find_videos(path):
        return VideoFolderReader(path)
    raise SourceError(
        f"source: {path} has no layout the bridge knows (weaksight video folder, TUM rgb.txt/depth.txt, "
        "camera_params.json samples, camera_intrinsics.yaml samples)"
    )


def make_reader(spec: str) -> Reader:
    kind, sep, arg = spec.partition(":")
    if not sep and kind not in ("synthetic", "realsense"):
        return sniff_reader(Path(spec))
    arg, _, variant = arg.partition("#")
    if kind == "folder":
        return VideoFolderReader(arg)
    if kind == "tum":
        return TumReader(arg)
    if kind == "uois":
        return UoisSampleReader(arg)
    if kind == "cleargrasp":
        return ClearGraspSampleReader(arg, variant or "transparent")
    if kind == "shared":
        base = shared_data_dir()
        if not arg or not (base / arg).is_dir():
            known = sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
            raise SourceError(
                f"shared: {arg!r} is not a sample folder in {base}; known: {', '.join(known) or 'none'}"
            )
        return sniff_reader(base / arg, variant)
    if kind == "synthetic":
        return SyntheticReader(parse_synth_options(arg))
    if kind == "realsense":
        serial, _, cfg = arg.partition("@")
        return RealSenseReader(serial, cfg or None)
    if kind == "rsbag":
        return RSBagReader(arg)
    raise SourceError(
        f"source: unknown kind {kind!r} in {spec!r}; known: {', '.join(SOURCE_KINDS)} (KIND:ARG)"
    )


def open_source(spec: str, options: SourceOptions | None = None, **kw: Any) -> FrameSource:
    """Open a source spec (``folder:PATH``, ``tum:PATH``, ``shared:NAME``, ``synthetic``, ``realsense``, ...)
    as an iterable of `Frame`s. Keyword arguments are `SourceOptions` fields (camera_id, loop, stride...)."""
    opts = replace(options, **kw) if options is not None else SourceOptions(**kw)
    return FrameSource(make_reader(spec), opts, spec)


def replay(spec: str, **kw: Any) -> Iterator[Frame]:
    """Frames of a source, in-process (the demo and tests use this instead of a bridge process)."""
    with open_source(spec, **kw) as src:
        yield from src
