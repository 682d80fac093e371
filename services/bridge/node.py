"""The bridge node: read a frame source, publish `Frame`s on ``<prefix>/cam/<camera>/frame`` at a set rate."""

from __future__ import annotations

import time
from typing import Literal

from pydantic import Field, field_validator

from common.bus import Bus, Delivery, open_bus
from common.config import ServiceConfig
from common.dataflow import Output, cfg
from common.keys import check_chunk
from common.messages import Frame
from common.service import Service
from services.bridge.core import FrameSource, SourceOptions, open_source
from services.bridge.preload import preload


class BridgeConfig(ServiceConfig):
    """Sensor bridge settings. Colour/depth compression are `bus.color_codec` / `bus.depth_codec`."""

    source: str = Field(
        "synthetic", description="folder:PATH | tum:PATH | shared:NAME | synthetic[:k=v,..] | realsense"
    )
    camera_id: str = Field("cam0", description="camera id: the key chunk <prefix>/cam/<camera_id>/frame")
    rate_hz: float | None = Field(
        None, ge=0, description="publish rate; None = the source's own fps, 0 = unpaced"
    )
    delivery: Literal["latest", "reliable"] = Field(
        "latest",
        description="latest: drop old frames for new (counted); reliable: block, as fast as consumers allow",
    )
    loop: bool = False
    start: int = Field(0, ge=0, description="first frame index (per video)")
    stop: int | None = Field(None, ge=1, description="one past the last frame index (per video)")
    stride: int = Field(1, ge=1, description="publish every stride-th frame")
    resize: float = Field(1.0, gt=0, le=4, description="spatial scale factor; intrinsics are scaled with it")
    max_frames: int | None = Field(None, ge=1, description="stop after this many frames in total")
    wait_for_subscriber_s: float = Field(0.0, ge=0, description="wait up to this long for a subscriber first")
    exit_when_done: bool = Field(
        True, description="exit when a finite source is exhausted (else keep serving status)"
    )
    linger_s: float = Field(
        0.5, ge=0, description="after the last frame, wait this long before closing the session"
    )
    preload: bool = Field(
        False, description="decode one pass of the source into memory first, then publish from there"
    )

    @field_validator("camera_id")
    @classmethod
    def _camera(cls, v: str) -> str:
        if v == "*":
            raise ValueError("camera_id: '*' is a wildcard, not a camera id")
        return check_chunk(v, "camera_id")

    def source_options(self) -> SourceOptions:
        return SourceOptions(
            camera_id=self.camera_id,
            start=self.start,
            stop=self.stop,
            stride=self.stride,
            resize=self.resize,
            max_frames=self.max_frames,
            loop=self.loop,
        )


class BridgeNode(Service):
    name = "bridge"
    config_class = BridgeConfig
    ports = (Output("frame", Frame, cfg("delivery"), camera=cfg("camera_id")),)

    def __init__(self, bus: Bus, config: BridgeConfig, source: FrameSource | None = None):
        super().__init__(bus, config)
        self.config: BridgeConfig = config
        self.source = source if source is not None else open_source(config.source, config.source_options())
        self.done = False
        self.exit_code = 0  # non-zero when the source failed: the launcher restarts a bridge that exits so

    @classmethod
    def from_config(cls, config: BridgeConfig) -> BridgeNode:
        # the source first: a missing camera or folder fails before any network is touched
        source = open_source(config.source, config.source_options())
        if config.preload:
            source = preload(source)
        return cls(open_bus(config.bus), config, source)

    def setup(self) -> None:
        delivery = Delivery(self.config.delivery)
        self.out = self.output(self.keys.frame(self.config.camera_id), Frame, delivery)
        rate = self.config.rate_hz
        self.rate_hz = self.source.fps if rate is None else rate
        self.counters.update({"rate_hz": self.rate_hz, "frames": 0, "late": 0, "bytes": 0, "bad_frames": 0})

    def _wait_for_subscriber(self) -> None:
        deadline = time.monotonic() + self.config.wait_for_subscriber_s
        matching = getattr(self.out, "matching", None)
        while matching is not None and self.running and time.monotonic() < deadline and not matching():
            time.sleep(0.02)

    def loop(self) -> None:
        if self.config.wait_for_subscriber_s > 0:
            self._wait_for_subscriber()
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else 0.0
        t0 = time.monotonic()
        next_t = t0
        try:
            for raw in self.source.raw_frames():
                if not self.running:
                    break
                if period:
                    wait = next_t - time.monotonic()
                    if wait > 0:
                        if self.stop_event.wait(wait):
                            break
                    elif wait < -period:  # fell behind a whole period: count it, do not burst to catch up
                        self.count("late")
                        next_t = time.monotonic()
                    next_t += period
                self._note_bad_frames()
                with self.handling(raw):
                    frame = self.source.to_frame(raw, stamp=time.time())
                    self.counters["bytes"] += self.out.put(frame)
                    self.count("frames")
                    elapsed = time.monotonic() - t0
                    if elapsed > 0:
                        self.counters["fps"] = round(self.counters["frames"] / elapsed, 2)
        except Exception as e:  # a reader that fails mid-stream ends the stream, visibly, with a failing exit
            self.record_error(f"source {self.config.source}: {type(e).__name__}: {e}")
            self.log.error("source failed: %s", e)
            self.exit_code = 1
        self._note_bad_frames()
        self.done = True
        self.log.info("published %d frames", self.counters["frames"])
        if self.config.linger_s and self.running:
            self.stop_event.wait(self.config.linger_s)  # let the last frames leave before the session closes
        if not self.config.exit_when_done:
            self.stop_event.wait()

    def _note_bad_frames(self) -> None:
        """Frames the source skipped (corrupt files): counted in the status, the last reason as its error."""
        n = getattr(self.source, "bad_frames", 0)
        if n > self.counters["bad_frames"]:
            self.counters["bad_frames"] = n
            self.skipped = n
            self.last_error = self.source.last_bad[:500]

    def teardown(self) -> None:
        self.source.close()
