"""`realsense[:SERIAL[@CONFIG.json]]`: a live Intel RealSense camera through open3d's RealSense support."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.dataset import Intrinsics
from services.bridge.readers.base import RawFrame, Reader, SourceError

KIND = "realsense"
REALSENSE_FPS = 30.0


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
        self.intrinsics, self.depth_scale, self.fps = o3d_metadata(md, REALSENSE_FPS)
        self.video = f"realsense-{serial or serials[0]}"

    def frames(self, start: int, stop: int | None, stride: int) -> Iterator[RawFrame]:
        i = 0
        while stop is None or i < stop:
            im = self.sensor.capture_frame(True, True)  # wait, align depth to colour
            if i >= start and (i - start) % stride == 0:
                color, depth = o3d_images(im)
                yield RawFrame(i, color, depth, self.intrinsics, self.depth_scale, None, self.video)
            i += 1

    def close(self) -> None:
        try:
            self.sensor.stop_capture()
        except Exception:
            pass


def o3d_metadata(md: Any, default_fps: float) -> tuple[Intrinsics, float, float]:
    k = np.asarray(md.intrinsics.intrinsic_matrix)
    intr = Intrinsics(
        int(md.width), int(md.height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    )
    units_per_metre = float(md.depth_scale) or 1000.0  # open3d stores units per metre (1000 for Z16 in mm)
    return intr, 1.0 / units_per_metre, float(getattr(md, "fps", 0) or default_fps)


def o3d_images(im: Any) -> tuple[np.ndarray, np.ndarray]:
    color = np.ascontiguousarray(np.asarray(im.color.to_legacy()))
    depth = np.ascontiguousarray(np.asarray(im.depth.to_legacy()))
    if color.ndim == 3 and color.shape[2] == 4:
        color = color[..., :3]
    if depth.ndim == 3:
        depth = depth[..., 0]
    return color.astype(np.uint8, copy=False), depth.astype(np.uint16, copy=False)


def from_spec(arg: str, variant: str = "") -> Reader:
    serial, _, cfg = arg.partition("@")
    return RealSenseReader(serial, cfg or None)
