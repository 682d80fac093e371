"""Segmenter node: Frames in, ProposalSets out, one per processed frame.

- Subscribes to ``<prefix>/cam/<camera>/frame`` with keep-latest delivery (depth `queue_depth`, default 1):
  when frames come faster than it works it takes the newest and counts the overwritten ones (`skipped`);
  no backlog can build up.
- Publishes ``<prefix>/cam/<camera_id of the frame>/proposals`` with reliable delivery, so the recogniser
  and the labeler see every set it made. A frame the core cannot use still yields a set with status
  "error"/"empty"/"timeout", so consumers see the gap and its reason.
"""

from __future__ import annotations

from pydantic import Field, field_validator

from common.bus import Bus, Delivery, Publisher
from common.config import ServiceConfig
from common.dataflow import Input, Output, cfg
from common.keys import check_chunk
from common.messages import Frame, ProposalSet
from common.service import Service
from services.segmenter.core import Segmenter, SegmenterConfig


class SegmenterNodeConfig(ServiceConfig):
    camera: str = Field("*", description="camera id to segment, '*' for every camera")
    queue_depth: int = Field(
        1, ge=1, le=64, description="newest frames kept while busy (1 = only the newest)"
    )
    segmenter: SegmenterConfig = Field(default_factory=SegmenterConfig)

    @field_validator("camera")
    @classmethod
    def _camera(cls, v: str) -> str:
        return check_chunk(v, "camera")


class SegmenterNode(Service):
    name = "segmenter"
    config_class = SegmenterNodeConfig
    ports = (
        Input("frame", Frame, Delivery.LATEST, camera=cfg("camera")),
        Output("proposals", ProposalSet, Delivery.RELIABLE, camera=cfg("camera"), doc="camera of the frame"),
    )

    def __init__(self, bus: Bus, config: SegmenterNodeConfig):
        super().__init__(bus, config)
        self.config: SegmenterNodeConfig = config
        self.core = Segmenter(config.segmenter)
        self.pubs: dict[str, Publisher[ProposalSet]] = {}

    def setup(self) -> None:
        self.frames = self.input(
            self.keys.frame(self.config.camera), Frame, Delivery.LATEST, self.config.queue_depth
        )
        if self.config.camera != "*":
            self._publisher(self.config.camera)
        self.counters.update({"frames": 0, "proposals": 0, "ok": 0, "empty": 0, "error": 0, "timeout": 0})

    def _publisher(self, camera: str) -> Publisher[ProposalSet]:
        pub = self.pubs.get(camera)
        if pub is None:
            pub = self.output(self.keys.proposals(camera), ProposalSet, Delivery.RELIABLE)
            self.pubs[camera] = pub
        return pub

    def handle(self, frame: Frame) -> ProposalSet:
        pset = self.core.process(frame)
        self.count("frames")
        self.count(pset.status)
        self.count("proposals", len(pset.proposals))
        self.counters["last_total_ms"] = pset.timings_ms.get("total", 0.0)
        if pset.status == "error":
            self.record_error(f"frame {frame.camera_id}/{frame.seq}: {pset.error}")
        self._publisher(frame.camera_id).put(pset)
        return pset

    def loop(self) -> None:
        for frame in self.receive(self.frames):
            with self.handling(frame):
                self.handle(frame)
            self.skipped = self.frames.stats.dropped + self.frames.stats.lost
