"""`weaksight view`: a Rerun viewer fed live from the bus or from a recording.

    weaksight view --camera c0                      # live: spawns the native Rerun viewer
    weaksight view runs/rec.mcap --save runs/rec.rrd  # a recording into an .rrd file (open with `rerun`)
    weaksight view --web                             # live, in Rerun's bundled web viewer on localhost

Entities (one set per camera; timelines ``log_time`` everywhere, ``capture_time`` and ``seq`` for camera
data):

| entity | archetype | from |
|---|---|---|
| ``world/<cam>`` | Transform3D camera-to-world | Frame.pose (when known) |
| ``world/<cam>/image`` | Pinhole | Frame.intrinsics |
| ``world/<cam>/image/rgb`` / ``depth`` | Image / DepthImage | Frame |
| ``world/<cam>/image/proposals`` | SegmentationImage (proposal index + 1) | ProposalSet masks |
| ``world/<cam>/image/proposals/boxes`` | Boxes2D "#index score" | ProposalSet |
| ``world/<cam>/image/semantic`` | SegmentationImage + AnnotationContext (class names, colours) | SemanticResult |
| ``world/<cam>/image/semantic/detections`` | Boxes2D "class confidence" | SemanticResult |
| ``world/<cam>/image/confidence`` | Image (probability x 255) | SemanticResult.confidence_map |
| ``world/semantic_cloud/<cam>`` | Points3D with class ids (world frame) | SemanticResult.cloud with a pose |
| ``world/<cam>/cloud`` | Points3D (camera frame) | SemanticResult.cloud without a pose |
| ``status/<service>/<instance>/<counter>`` | Scalars | every service's status (in, out, errors, ...) |
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from common.masks import rle_decode
from common.messages import Frame, Message, ProposalSet, SemanticResult, ServiceStatus
from common.recording import iter_messages
from services.recognizer.overlay import PALETTE, UNUSABLE_RGB
from weaksight.ops.common import BusFlags, with_bus_flags

log = logging.getLogger("weaksight.view")
STATUS_FIELDS = ("messages_in", "messages_out", "errors", "dropped", "skipped", "uptime_s")


def _rr() -> Any:
    import rerun as rr

    return rr


class RerunLogger:
    """Logs weaksight messages into one Rerun recording stream."""

    def __init__(self, recording: Any):
        self.rr = _rr()
        self.rec = recording
        self.classes: dict[str, tuple[str, ...]] = {}  # per entity holding a context: classes logged
        self.posed: set[str] = set()
        self.counts: dict[str, int] = {}

    def _times(self, log_ns: int, stamp: float | None = None, seq: int | None = None) -> None:
        rr = self.rr
        rr.reset_time(recording=self.rec)
        rr.set_time("log_time", timestamp=log_ns * 1e-9, recording=self.rec)
        if stamp:
            rr.set_time("capture_time", timestamp=stamp, recording=self.rec)
        if seq is not None:
            rr.set_time("seq", sequence=seq, recording=self.rec)

    def _log(self, path: str, *what: Any, static: bool = False) -> None:
        self.rr.log(path, *what, static=static, recording=self.rec)
        self.counts[path] = self.counts.get(path, 0) + 1

    def log(self, msg: Message, log_ns: int | None = None) -> None:
        log_ns = log_ns or time.time_ns()
        if isinstance(msg, Frame):
            self.frame(msg, log_ns)
        elif isinstance(msg, ProposalSet):
            self.proposals(msg, log_ns)
        elif isinstance(msg, SemanticResult):
            self.semantic(msg, log_ns)
        elif isinstance(msg, ServiceStatus):
            self.status(msg, log_ns)

    def frame(self, f: Frame, log_ns: int) -> None:
        rr, cam = self.rr, f.camera_id
        self._times(log_ns, f.stamp, f.seq)
        k = f.intrinsics
        if f.pose is not None:
            m = np.asarray(f.pose, np.float64)
            self._log(f"world/{cam}", rr.Transform3D(translation=m[:3, 3], mat3x3=m[:3, :3]))
            self.posed.add(cam)
        self._log(
            f"world/{cam}/image",
            rr.Pinhole(
                focal_length=[k.fx, k.fy],
                principal_point=[k.cx, k.cy],
                width=k.width,
                height=k.height,
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
        )
        self._log(f"world/{cam}/image/rgb", rr.Image(np.asarray(f.color)))
        self._log(f"world/{cam}/image/depth", rr.DepthImage(np.asarray(f.depth), meter=1.0 / f.depth_scale))

    def proposals(self, ps: ProposalSet, log_ns: int) -> None:
        rr, cam = self.rr, ps.camera_id
        self._times(log_ns, ps.frame_stamp, ps.seq)
        h, w = ps.image_size
        seg = np.zeros((h, w), np.uint16)
        for p in ps.proposals:
            seg[rle_decode(p.mask).astype(bool)] = p.index + 1
        self._log(f"world/{cam}/image/proposals", rr.SegmentationImage(seg))
        boxes = np.array([p.box for p in ps.proposals], np.float32).reshape(-1, 4)
        self._log(
            f"world/{cam}/image/proposals/boxes",
            rr.Boxes2D(
                array=boxes,
                array_format=rr.Box2DFormat.XYXY,
                labels=[f"#{p.index} {p.score:.2f}" for p in ps.proposals],
                class_ids=[p.index + 1 for p in ps.proposals],
            ),
        )

    def _context(self, path: str, classes: list[str]) -> None:
        key = tuple(classes)
        if self.classes.get(path) == key:
            return
        self.classes[path] = key
        rr = self.rr
        infos = [rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0))]
        infos += [
            rr.AnnotationInfo(id=i + 1, label=name, color=tuple(int(c) for c in PALETTE[i % len(PALETTE)]))
            for i, name in enumerate(classes)
        ]
        infos.append(rr.AnnotationInfo(id=255, label="unusable", color=UNUSABLE_RGB))
        self._log(path, rr.AnnotationContext(infos), static=True)

    def semantic(self, r: SemanticResult, log_ns: int) -> None:
        rr, cam = self.rr, r.camera_id
        self._times(log_ns, r.frame_stamp, r.seq)
        path = f"world/{cam}/image/semantic"
        self._context(path, r.classes)
        if r.label_map is not None:
            self._log(path, rr.SegmentationImage(np.asarray(r.label_map)))
        if r.confidence_map is not None:  # probability x 255 per pixel
            self._log(
                f"world/{cam}/image/confidence", rr.Image(np.asarray(r.confidence_map), color_model="L")
            )
        withbox = [x for x in r.results if x.box is not None]
        self._log(
            f"{path}/detections",
            rr.Boxes2D(
                array=np.array([x.box for x in withbox], np.float32).reshape(-1, 4),
                array_format=rr.Box2DFormat.XYXY,
                labels=[f"{x.class_name} {x.probability:.2f}" if x.usable else "unusable" for x in withbox],
                class_ids=[x.class_index + 1 if x.usable else 255 for x in withbox],
            ),
        )
        if r.cloud is not None and len(r.cloud):
            c = np.asarray(r.cloud, np.float32)
            cpath = "world/semantic_cloud" if cam in self.posed else f"world/{cam}/cloud"
            self._context(cpath, r.classes)
            ent = f"world/semantic_cloud/{cam}" if cam in self.posed else f"{cpath}/points"
            self._log(ent, rr.Points3D(c[:, :3], class_ids=c[:, 3].astype(np.uint16), radii=0.003))

    def status(self, st: ServiceStatus, log_ns: int) -> None:
        rr = self.rr
        self._times(log_ns)
        base = f"status/{st.service}/{st.instance}"
        values = {f: float(getattr(st, f)) for f in STATUS_FIELDS}
        for k, v in st.counters.items():
            if isinstance(v, int | float) and np.isfinite(v):
                values[k.replace("/", "_")] = float(v)
        for name, v in values.items():
            self._log(f"{base}/{name}", rr.Scalars(v))


def open_recording(
    save: Path | None, web: bool, web_port: int, grpc_port: int, spawn: bool
) -> tuple[Any, str]:
    """A Rerun recording stream with the sinks asked for; returns (stream, web viewer URL or '')."""
    rr = _rr()
    import rerun.blueprint as rrb

    rec = rr.RecordingStream("weaksight")
    # every entity is on log_time (status counters only there): show that timeline, views laid out by Rerun
    blueprint = rrb.Blueprint(rrb.TimePanel(timeline="log_time"), auto_layout=True, auto_views=True)
    sinks: list[Any] = []
    url = ""
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if web:
        server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port)
        sinks.append(server)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server.uri)
        url = f"http://127.0.0.1:{web_port}/?url={server.uri}"
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    elif spawn:
        rec.spawn(default_blueprint=blueprint)
    return rec, url


def view_recording(paths: Iterable[str | Path], logger: RerunLogger, topics: list[str] | None = None) -> int:
    """Log every weaksight message of the recordings; returns how many were logged."""
    n = 0
    for p in paths:
        for m in iter_messages(p, topics):
            if m.kind not in ("Frame", "ProposalSet", "SemanticResult", "ServiceStatus"):
                continue
            try:
                logger.log(m.decode(), m.log_time)
                n += 1
            except Exception as e:  # noqa: BLE001 - one bad message never stops the viewer
                log.warning("%s: %s", m.topic, e)
    return n


def view_live(
    bus: Any, logger: RerunLogger, camera: str, stop: threading.Event, status_every: float = 1.0
) -> None:
    """Keep-newest subscriptions to the camera's streams, status polled every `status_every` s."""
    from common.bus import Delivery
    from common.codec import CodecError

    k = bus.keys
    subs = [
        bus.subscribe(k.frame(camera), Frame, Delivery.LATEST, 2),
        bus.subscribe(k.proposals(camera), ProposalSet, Delivery.LATEST, 4),
        bus.subscribe(k.semantic(camera), SemanticResult, Delivery.LATEST, 4),
    ]
    next_status = 0.0
    try:
        while not stop.is_set():
            got = False
            for s in subs:
                env = s.recv_envelope(0.0)
                if env is not None:
                    got = True
                    logger.log(env.msg, int(env.received_at * 1e9))
            if status_every > 0 and time.monotonic() >= next_status:
                next_status = time.monotonic() + status_every
                try:
                    for _key, data, err in bus.request_raw(k.status(), None, 1.0):
                        if data and not err:
                            try:
                                logger.log(bus.codec.decode(data, ServiceStatus))
                            except CodecError:
                                pass
                except Exception as e:  # noqa: BLE001 - nobody answers yet
                    log.debug("status: %s", e)
            if not got:
                stop.wait(0.01)
    finally:
        for s in subs:
            s.close()


def register(app: typer.Typer) -> None:
    @app.command("view")
    @with_bus_flags
    def view_cmd(
        files: Annotated[
            list[Path] | None, typer.Argument(help="MCAP recordings (default: live from the bus)")
        ] = None,
        camera: Annotated[str, typer.Option("--camera", help="camera to show live ('*': all)")] = "*",
        save: Annotated[Path | None, typer.Option("--save", help="write a Rerun .rrd file")] = None,
        web: Annotated[bool, typer.Option("--web", help="serve Rerun's web viewer on localhost")] = False,
        web_port: Annotated[int, typer.Option("--web-port", help="web viewer port")] = 9090,
        grpc_port: Annotated[
            int, typer.Option("--grpc-port", help="Rerun data port the web viewer reads")
        ] = 9876,
        *,
        bus_flags: BusFlags,
    ) -> None:
        """Show frames, depth, proposals, semantic maps, the 3D semantic cloud and status counters in Rerun."""
        from rich.console import Console

        from common.recording import RecordingError, read_info

        err = Console(stderr=True)
        try:
            for f in files or []:
                read_info(f)
        except RecordingError as e:
            err.print(f"[red]view: {e}[/red]")
            raise typer.Exit(2) from None
        rec, url = open_recording(save, web, web_port, grpc_port, spawn=not (save or web))
        if url:  # one plain line (tests and scripts read the URL from it)
            print(f"Rerun web viewer at {url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        logger = RerunLogger(rec)
        stop = threading.Event()
        import signal

        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        try:
            if files:
                n = view_recording(files, logger)
                err.print(f"logged {n} messages from {len(files)} recording(s)")
                rec.flush()
                if web:
                    while not stop.wait(0.5):  # keep serving until Ctrl-C
                        pass
            else:
                bus = bus_flags.open()
                try:
                    view_live(bus, logger, camera, stop)
                finally:
                    bus.close()
        except KeyboardInterrupt:
            pass
        finally:
            rec.flush()
            if save is not None:
                rec.disconnect()
                err.print(f"wrote {save}")


def main() -> None:
    """`python -m weaksight.view ...`: the viewer without importing every service (fast start)."""
    app = typer.Typer(add_completion=False)
    register(app)
    app()


if __name__ == "__main__":
    main()
