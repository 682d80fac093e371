"""Segmenter node: Frames in, ProposalSets out, one per processed frame.

- Subscribes to ``<prefix>/cam/<camera>/frame`` with keep-latest delivery (depth `queue_depth`, default 1):
  when frames come faster than it works it takes the newest and counts the overwritten ones (`skipped`);
  no backlog can build up.
- Publishes ``<prefix>/cam/<camera_id of the frame>/proposals`` with reliable delivery, so the recogniser
  and the labeler see every set it made. A frame the core cannot use still yields a set with status
  "error"/"empty"/"timeout", so consumers see the gap and its reason.
- Keeps every set with proposals in a durable outbox (common/outbox.py, ``outbox`` folder) until the labeler
  acknowledges it (``ProposalAck`` on ``keys.proposal_acks(camera)``); a set unacknowledged for
  ``resend_after_s`` goes again through the labeler's acknowledged ``ingest`` request, so a labeler killed
  and restarted (or a segmenter restarted) loses no set. The outbox keeps sets only once it has seen a
  labeler (its liveliness token or an ack; remembered on disk), so a deployment without one writes nothing
  (``outbox_waiting`` counts the sets not kept before that). ``outbox = ""`` turns it off.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator

from common.bus import Bus, Delivery, Publisher
from common.codec import CodecError
from common.config import ServiceConfig
from common.dataflow import Input, Output, Queries, cfg
from common.keys import check_chunk
from common.messages import Ack, Frame, ProposalAck, ProposalSet, new_id
from common.outbox import Entry, Outbox, OutboxError, resend_due
from common.service import Service
from services.segmenter.core import Segmenter, SegmenterConfig


class SegmenterNodeConfig(ServiceConfig):
    camera: str = Field("*", description="camera id to segment, '*' for every camera")
    queue_depth: int = Field(
        1,
        ge=1,
        le=64,
        description="frames kept in memory while busy (latest: the newest n; reliable: before spilling)",
    )
    frame_delivery: Literal["latest", "reliable"] = Field(
        "latest",
        description="latest: live, skip to the newest frame when busy (counted); reliable: segment every "
        "frame in order, a backlog waiting in memory (queue_depth) then on disk (bus.spill_max_mb) - for "
        "ingesting recorded videos, where a skipped frame is lost training data",
    )
    segmenter: SegmenterConfig = Field(default_factory=SegmenterConfig)
    outbox: Path | None = Field(
        Path("segmenter-outbox"),
        description="folder of the durable outbox keeping sets until the labeler acks them ('' = off)",
    )
    outbox_max_mb: float = Field(
        512.0, gt=0, description="outbox bound on disk; past it the oldest go (counted)"
    )
    outbox_durability: Literal["normal", "full"] = Field(
        "normal", description="normal survives a killed process, full also a power loss (fsync per set)"
    )
    resend_after_s: float = Field(3.0, gt=0, description="resend a set the labeler has not acked by then")

    @field_validator("outbox", mode="before")
    @classmethod
    def _outbox(cls, v: object) -> object:
        return None if v in ("", None) else v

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
        Input("proposal_acks", ProposalAck, Delivery.RELIABLE, camera=cfg("camera"), doc="outbox: stored"),
        Queries("labeler_api", ProposalSet, Ack, verb=("ingest",), doc="outbox: resend unacked sets"),
    )

    def __init__(self, bus: Bus, config: SegmenterNodeConfig):
        super().__init__(bus, config)
        self.config: SegmenterNodeConfig = config
        self.core = Segmenter(config.segmenter)
        self.pubs: dict[str, Publisher[ProposalSet]] = {}
        self.outbox: Outbox | None = None
        self._threads: list[threading.Thread] = []
        self._looked_for_labeler = 0.0

    def setup(self) -> None:
        cfg = self.config
        delivery = Delivery.RELIABLE if cfg.frame_delivery == "reliable" else Delivery.LATEST
        self.frames = self.input(self.keys.frame(cfg.camera), Frame, delivery, cfg.queue_depth)
        if cfg.camera != "*":
            self._publisher(cfg.camera)
        self.counters.update({"frames": 0, "proposals": 0, "ok": 0, "empty": 0, "error": 0, "timeout": 0})
        if cfg.outbox is not None:
            name = "all" if cfg.camera == "*" else cfg.camera
            try:
                self.outbox = Outbox(
                    cfg.outbox / f"{name}.sqlite",
                    int(cfg.outbox_max_mb * 2**20),
                    durability=cfg.outbox_durability,
                )
            except OutboxError as e:
                raise SystemExit(f"segmenter: outbox {cfg.outbox}: {e}") from None
            self.acks = self.input(self.keys.proposal_acks(cfg.camera), ProposalAck, Delivery.RELIABLE, 256)
            for target in (self._ack_loop, self._resend_loop):
                t = threading.Thread(target=target, name=f"segmenter-{target.__name__[1:]}", daemon=True)
                t.start()
                self._threads.append(t)

    def teardown(self) -> None:
        for t in self._threads:
            t.join(timeout=15.0)
        if self.outbox is not None:
            self.outbox.close()

    # --- the outbox ---------------------------------------------------------------------------------
    def _ack_loop(self) -> None:
        for ack in self.receive(self.acks):
            with self.handling(ack):
                self.outbox.arm()
                self.outbox.ack(ack.set_ids)

    def _labeler_seen(self) -> bool:
        """Whether the outbox keeps sets: armed for good once a labeler was seen (looked for at most 1/s)."""
        if self.outbox.armed:
            return True
        now = time.monotonic()
        if now - self._looked_for_labeler >= 1.0:
            self._looked_for_labeler = now
            if self.bus.alive(self.keys.alive("labeler"), timeout=0.5):
                self.outbox.arm()
        return self.outbox.armed

    def _resend_loop(self) -> None:
        while not self.stop_event.wait(min(1.0, self.config.resend_after_s / 2)):
            with self.handling("outbox resend"):
                if not self._labeler_seen():
                    continue
                res = resend_due(self.outbox, self._resend, self.config.resend_after_s)
                self.count("outbox_unanswered", res["unanswered"])

    def _resend(self, e: Entry) -> bool | None:
        """One set through the labeler's acknowledged ingest: True stored, False refused, None no answer."""
        replies = self.bus.request_raw(self.keys.labeler_api("ingest"), e.payload, self.config.resend_after_s)
        refused = None
        for _key, data, err in replies:
            if err or data is None:
                continue  # busy, or a failure inside the handler: try again later
            try:
                ack = self.bus.codec.decode(data, Ack)
            except CodecError:
                continue
            if ack.ok:
                return True
            refused = ack.detail
        if refused is not None:
            self.record_error(f"outbox: the labeler refused set {e.id}: {refused}")
            return False
        return None

    def status(self):  # type: ignore[override]
        st = super().status()
        if self.outbox is not None:
            st.counters.update({f"outbox.{k}": float(v) for k, v in self.outbox.stats().items()})
        return st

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
        pub = self._publisher(frame.camera_id)
        pset.set_id = pset.set_id or new_id()
        payload = pub.encode(pset)
        if self.outbox is not None and pset.proposals:  # kept before it is sent: an ack never comes first
            if self._labeler_seen():
                self.outbox.add(pset.set_id, pub.key, payload)
            else:
                self.count("outbox_waiting")
        pub.put_payload(payload)
        return pset

    def loop(self) -> None:
        for frame in self.receive(self.frames):
            with self.handling(frame):
                self.handle(frame)
            self.skipped = self.frames.stats.dropped + self.frames.stats.lost
