"""Foxglove-compatible channels for a recording, so it opens with pictures in Foxglove or Lichtblick.

`weaksight record --foxglove` adds them while recording, `weaksight export foxglove IN OUT` to an existing
recording (OUT = IN's channels unchanged + these). Messages are Foxglove's well-known schemas encoded as
protobuf by `foxglove-sdk` (schema = the FileDescriptorSet the SDK ships, encoding ``protobuf``):

| topic | schema | from |
|---|---|---|
| ``/<camera>/color`` | foxglove.RawImage (rgb8) | Frame.color |
| ``/<camera>/depth`` | foxglove.RawImage (16UC1, depth units of Frame.depth_scale) | Frame.depth |
| ``/<camera>/calibration`` | foxglove.CameraCalibration (pinhole, no distortion) | Frame.intrinsics |
| ``/tf`` | foxglove.FrameTransform world -> camera | Frame.pose (when known) |
| ``/<camera>/proposals`` | foxglove.ImageAnnotations: box + "#index score" per proposal | ProposalSet |
| ``/<camera>/detections`` | foxglove.ImageAnnotations: box + "class confidence", class colours | SemanticResult |
| ``/<camera>/semantic`` | foxglove.RawImage (rgb8): label map in class colours with a colour legend | SemanticResult |
| ``/<camera>/semantic_cloud`` | foxglove.PointCloud x, y, z, rgba, class, confidence | SemanticResult.cloud |

Every image-like channel has ``frame_id = <camera>``; the cloud is in ``world`` when the frame had a pose
(``/tf`` links the two), else in the camera frame. Colours are the overlay palette
(services/recognizer/overlay.py): class k of `classes` is ``PALETTE[k % 10]``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer

from common.codec import DEFAULT_CODEC
from common.messages import Frame, ProposalSet, SemanticResult
from common.recording import parse_encoding
from services.recognizer.overlay import PALETTE, UNUSABLE_RGB

log = logging.getLogger("weaksight.foxglove")

FOX_ENCODING = "protobuf"
Derived = tuple[
    str, tuple[str, str, bytes], str, bytes
]  # topic, (schema name, encoding, data), msg enc, data


def _fox() -> Any:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import foxglove.messages as fm
    return fm


def _ts(fm: Any, t: float) -> Any:
    sec = int(t)
    return fm.Timestamp(sec=sec, nsec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def _rgba(fm: Any, rgb: tuple[int, int, int] | np.ndarray, a: float = 1.0) -> Any:
    r, g, b = (int(c) for c in rgb)
    return fm.Color(r=r / 255, g=g / 255, b=b / 255, a=a)


def class_rgb(k: int) -> tuple[int, int, int]:
    """Colour of class index k (0-based, as ProposalResult.class_index)."""
    return tuple(int(c) for c in PALETTE[k % len(PALETTE)])


def rotation_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation -> (x, y, z, w)."""
    m = np.asarray(r, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


def semantic_image(result: SemanticResult) -> np.ndarray | None:
    """The label map in class colours (black background) with a legend of the classes present, RGB."""
    if result.label_map is None:
        return None
    lm = np.asarray(result.label_map)
    img = np.zeros((*lm.shape, 3), np.uint8)
    fg = lm > 0
    img[fg] = PALETTE[(lm[fg].astype(np.int64) - 1) % len(PALETTE)]
    present = [int(k) for k in np.unique(lm) if k > 0]
    scale = max(0.4, min(lm.shape) / 900)
    row = int(22 * scale / 0.5)
    for i, k in enumerate(present):
        y = 6 + i * row
        name = result.classes[k - 1] if k - 1 < len(result.classes) else f"class {k}"
        cv2.rectangle(img, (6, y), (6 + row - 4, y + row - 4), tuple(int(c) for c in class_rgb(k - 1)), -1)
        cv2.putText(
            img,
            name,
            (10 + row, y + row - 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return img


class FoxgloveConverter:
    """Bus messages -> Foxglove messages (see the module doc for the topics)."""

    def __init__(self) -> None:
        self.fm = _fox()
        self._schemas: dict[str, tuple[str, str, bytes]] = {}
        self.poses: dict[str, list[list[float]]] = {}

    def schema(self, cls: Any) -> tuple[str, str, bytes]:
        s = self._schemas.get(cls.__name__)
        if s is None:
            sc = cls.get_schema()
            s = self._schemas[cls.__name__] = (sc.name, sc.encoding, bytes(sc.data))
        return s

    def _out(self, topic: str, msg: Any) -> Derived:
        return (topic, self.schema(type(msg)), FOX_ENCODING, msg.encode())

    def convert(self, key: str, encoding: str, payload: bytes, log_ns: int = 0) -> list[Derived]:
        parsed = parse_encoding(encoding)
        kind = parsed[0] if parsed else None
        if kind == "Frame":
            return self.frame(DEFAULT_CODEC.decode(payload, Frame))
        if kind == "ProposalSet":
            return self.proposals(DEFAULT_CODEC.decode(payload, ProposalSet))
        if kind == "SemanticResult":
            return self.semantic(DEFAULT_CODEC.decode(payload, SemanticResult))
        return []

    def frame(self, f: Frame) -> list[Derived]:
        fm, cam = self.fm, f.camera_id
        ts = _ts(fm, f.stamp)
        color = np.ascontiguousarray(f.color)
        depth = np.ascontiguousarray(f.depth, dtype="<u2")
        h, w = color.shape[:2]
        k = f.intrinsics
        out = [
            self._out(
                f"/{cam}/color",
                fm.RawImage(
                    timestamp=ts,
                    frame_id=cam,
                    width=w,
                    height=h,
                    encoding="rgb8",
                    step=w * 3,
                    data=color.tobytes(),
                ),
            ),
            self._out(
                f"/{cam}/depth",
                fm.RawImage(
                    timestamp=ts,
                    frame_id=cam,
                    width=depth.shape[1],
                    height=depth.shape[0],
                    encoding="16UC1",
                    step=depth.shape[1] * 2,
                    data=depth.tobytes(),
                ),
            ),
            self._out(
                f"/{cam}/calibration",
                fm.CameraCalibration(
                    timestamp=ts,
                    frame_id=cam,
                    width=k.width,
                    height=k.height,
                    distortion_model="plumb_bob",
                    D=[0.0] * 5,
                    K=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
                    R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                ),
            ),
        ]
        if f.pose is not None:
            self.poses[cam] = f.pose
            out.append(self._transform(cam, f.pose, ts))
        return out

    def _transform(self, cam: str, pose: list[list[float]], ts: Any) -> Derived:
        fm = self.fm
        m = np.asarray(pose, np.float64)
        x, y, z, w = rotation_to_quaternion(m[:3, :3])
        t = m[:3, 3]
        return self._out(
            "/tf",
            fm.FrameTransform(
                timestamp=ts,
                parent_frame_id="world",
                child_frame_id=cam,
                translation=fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                rotation=fm.Quaternion(x=x, y=y, z=z, w=w),
            ),
        )

    def _box(self, box: tuple[int, int, int, int], rgb: Any, text: str, ts: Any) -> tuple[Any, Any]:
        fm = self.fm
        x0, y0, x1, y1 = (float(v) for v in box)
        pts = [fm.Point2(x=x0, y=y0), fm.Point2(x=x1, y=y0), fm.Point2(x=x1, y=y1), fm.Point2(x=x0, y=y1)]
        line = fm.PointsAnnotation(
            timestamp=ts,
            type=fm.PointsAnnotationType.LineLoop,
            points=pts,
            outline_color=_rgba(fm, rgb),
            thickness=2.0,
        )
        label = fm.TextAnnotation(
            timestamp=ts,
            position=fm.Point2(x=x0, y=max(y0 - 2.0, 10.0)),
            text=text,
            font_size=12.0,
            text_color=_rgba(fm, (255, 255, 255)),
            background_color=_rgba(fm, rgb, 0.7),
        )
        return line, label

    def proposals(self, ps: ProposalSet) -> list[Derived]:
        fm = self.fm
        ts = _ts(fm, ps.frame_stamp or ps.stamp)
        lines, texts = [], []
        for p in ps.proposals:
            rgb = class_rgb(p.index)
            line, label = self._box(p.box, rgb, f"#{p.index} {p.score:.2f}", ts)
            lines.append(line)
            texts.append(label)
        return [
            self._out(
                f"/{ps.camera_id}/proposals", fm.ImageAnnotations(timestamp=ts, points=lines, texts=texts)
            )
        ]

    def semantic(self, r: SemanticResult) -> list[Derived]:
        fm, cam = self.fm, r.camera_id
        ts = _ts(fm, r.frame_stamp or r.stamp)
        lines, texts = [], []
        for res in r.results:
            if res.box is None:
                continue
            if res.usable:
                rgb, text = class_rgb(res.class_index), f"{res.class_name} {res.probability:.2f}"
            else:
                rgb, text = UNUSABLE_RGB, f"unusable: {res.reason[:40]}"
            line, label = self._box(res.box, rgb, text, ts)
            lines.append(line)
            texts.append(label)
        meta = [fm.KeyValuePair(key="model_version", value=r.model_version)]
        out = [
            self._out(
                f"/{cam}/detections",
                fm.ImageAnnotations(timestamp=ts, points=lines, texts=texts, metadata=meta),
            )
        ]
        img = semantic_image(r)
        if img is not None:
            h, w = img.shape[:2]
            out.append(
                self._out(
                    f"/{cam}/semantic",
                    fm.RawImage(
                        timestamp=ts,
                        frame_id=cam,
                        width=w,
                        height=h,
                        encoding="rgb8",
                        step=w * 3,
                        data=img.tobytes(),
                    ),
                )
            )
        if r.cloud is not None and len(r.cloud):
            out.append(self._out(f"/{cam}/semantic_cloud", self.cloud(r, ts)))
        return out

    def cloud(self, r: SemanticResult, ts: Any) -> Any:
        fm = self.fm
        c = np.asarray(r.cloud, np.float32)
        rec = np.zeros(
            len(c),
            dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "u1", 4), ("cls", "<f4"), ("p", "<f4")],
        )
        rec["x"], rec["y"], rec["z"] = c[:, 0], c[:, 1], c[:, 2]
        k = np.clip(c[:, 3], 1, None).astype(np.int64) - 1  # label k >= 1 is classes[k - 1]
        rec["rgba"][:, :3] = PALETTE[k % len(PALETTE)]
        rec["rgba"][:, 3] = 255
        rec["cls"], rec["p"] = c[:, 3], c[:, 4]
        t = fm.PackedElementFieldNumericType
        fields = [
            fm.PackedElementField(name="x", offset=0, type=t.Float32),
            fm.PackedElementField(name="y", offset=4, type=t.Float32),
            fm.PackedElementField(name="z", offset=8, type=t.Float32),
            fm.PackedElementField(name="red", offset=12, type=t.Uint8),
            fm.PackedElementField(name="green", offset=13, type=t.Uint8),
            fm.PackedElementField(name="blue", offset=14, type=t.Uint8),
            fm.PackedElementField(name="alpha", offset=15, type=t.Uint8),
            fm.PackedElementField(name="class", offset=16, type=t.Float32),
            fm.PackedElementField(name="confidence", offset=20, type=t.Float32),
        ]
        frame_id = "world" if r.camera_id in self.poses else r.camera_id
        return fm.PointCloud(
            timestamp=ts,
            frame_id=frame_id,
            point_stride=rec.dtype.itemsize,
            fields=fields,
            data=rec.tobytes(),
        )


def export_foxglove(src: str | Path, dst: str | Path, compression: str = "zstd") -> dict[str, int]:
    """Copy `src` into `dst` (channels, messages, metadata unchanged) and add the Foxglove channels.

    `src` is streamed record by record, so a recording cut short by a crash exports up to its last chunk."""
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    from common.recording import PROFILE, _open

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"export: {dst} would overwrite its own input")
    conv = FoxgloveConverter()
    counts: dict[str, int] = {}
    comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[
        compression
    ]
    from mcap.records import Channel, Metadata, Schema
    from mcap.records import Message as McapMessage

    dst.parent.mkdir(parents=True, exist_ok=True)
    with _open(src) as f, dst.open("wb") as out:
        w = Writer(out, compression=comp, chunk_size=1024 * 1024)
        w.start(profile=PROFILE, library="weaksight export foxglove")
        schemas: dict[int, int] = {}
        chans: dict[int, tuple[int, Channel]] = {}
        derived: dict[str, int] = {}
        fox_schemas: dict[str, int] = {}
        it = StreamReader(f, skip_magic=False).records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception:  # noqa: BLE001 - truncated tail of a crashed recording
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in chans:
                chans[rec.id] = (
                    w.register_channel(
                        rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), dict(rec.metadata)
                    ),
                    rec,
                )
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, McapMessage) and rec.channel_id in chans:
                cid, ch = chans[rec.channel_id]
                w.add_message(
                    cid,
                    log_time=rec.log_time,
                    data=rec.data,
                    publish_time=rec.publish_time,
                    sequence=rec.sequence,
                )
                try:
                    items = conv.convert(
                        ch.topic, ch.metadata.get("zenoh_encoding", ""), rec.data, rec.log_time
                    )
                except Exception as e:  # noqa: BLE001 - one bad message never stops the export
                    log.warning("export: %s: %s", ch.topic, e)
                    continue
                for topic, (sname, senc, sdata), menc, data in items:
                    if topic not in derived:
                        if sname not in fox_schemas:
                            fox_schemas[sname] = w.register_schema(sname, senc, sdata)
                        derived[topic] = w.register_channel(
                            topic, menc, fox_schemas[sname], {"derived": "foxglove"}
                        )
                    w.add_message(derived[topic], log_time=rec.log_time, data=data, publish_time=rec.log_time)
                    counts[topic] = counts.get(topic, 0) + 1
        w.finish()
    return counts


def register(app: typer.Typer) -> None:
    export_app = typer.Typer(help="Export recordings for other tools.", no_args_is_help=True)

    @export_app.command("foxglove")
    def export_cmd(
        src: Annotated[Path, typer.Argument(help="a weaksight MCAP recording")],
        dst: Annotated[Path, typer.Argument(help="MCAP file to write (the recording + Foxglove channels)")],
        compression: Annotated[str, typer.Option("--compression", help="none | lz4 | zstd")] = "zstd",
    ) -> None:
        """Add Foxglove-schema channels (images, annotations, cloud, calibration) to a recording."""
        from rich.console import Console

        from common.recording import RecordingError

        err = Console(stderr=True)
        try:
            counts = export_foxglove(src, dst, compression)
        except (RecordingError, ValueError, KeyError) as e:
            err.print(f"[red]export: {e}[/red]")
            raise typer.Exit(2) from None
        for t, n in sorted(counts.items()):
            err.print(f"{t}: {n}")
        err.print(f"wrote {dst}")

    app.add_typer(export_app, name="export", help="Export recordings (Foxglove channels).")
