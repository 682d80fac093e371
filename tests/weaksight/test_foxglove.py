"""Foxglove channels: `weaksight export foxglove` and `record --foxglove` write Foxglove's well-known schemas
(protobuf, as foxglove-sdk encodes them); every message decodes against the schema stored in the file, and
the decoded fields say what the weaksight messages said."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from fixtures.net import wait_until
from fixtures.recording import CLASSES, make_recording
from mcap.reader import make_reader

from common.bus import Delivery, MemoryBus, MemoryNetwork
from common.messages import Frame, ProposalSet, SemanticResult
from common.recording import iter_messages
from weaksight.foxglove_export import export_foxglove, rotation_to_quaternion

pytest.importorskip("mcap_protobuf")

TOPICS = {
    "/test/color": "foxglove.RawImage",
    "/test/depth": "foxglove.RawImage",
    "/test/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransform",
    "/test/proposals": "foxglove.ImageAnnotations",
    "/test/detections": "foxglove.ImageAnnotations",
    "/test/semantic": "foxglove.RawImage",
    "/test/semantic_cloud": "foxglove.PointCloud",
}


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return make_recording(tmp_path_factory.mktemp("fox") / "run.mcap", n_frames=2)


def decoded(path: Path) -> dict[str, list]:
    """topic -> protobuf messages decoded with the schema stored in the file (validated by the decoder)."""
    from mcap_protobuf.decoder import DecoderFactory

    out: dict[str, list] = {}
    with path.open("rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        summary = r.get_summary()
        for ch in summary.channels.values():
            if ch.topic in TOPICS:
                sch = summary.schemas[ch.schema_id]
                assert (sch.name, sch.encoding, ch.message_encoding) == (
                    TOPICS[ch.topic],
                    "protobuf",
                    "protobuf",
                )
        for _sch, ch, _msg, dec in r.iter_decoded_messages(topics=list(TOPICS), log_time_order=False):
            assert dec.DESCRIPTOR.full_name == TOPICS[ch.topic]
            out.setdefault(ch.topic, []).append(dec)
    return out


def check(path: Path, source: Path) -> None:
    msgs = {m.kind: m.decode() for m in iter_messages(source) if m.kind}
    frame: Frame = msgs["Frame"]
    pset: ProposalSet = msgs["ProposalSet"]
    sem: SemanticResult = msgs["SemanticResult"]
    got = decoded(path)
    assert set(got) == set(TOPICS)
    color, depth = got["/test/color"][-1], got["/test/depth"][-1]
    h, w = frame.color.shape[:2]
    assert (color.width, color.height, color.encoding, color.step) == (w, h, "rgb8", 3 * w)
    assert np.array_equal(np.frombuffer(color.data, np.uint8).reshape(h, w, 3), frame.color)
    assert (depth.encoding, depth.step) == ("16UC1", 2 * w)
    assert np.array_equal(np.frombuffer(depth.data, "<u2").reshape(h, w), frame.depth)
    assert color.frame_id == depth.frame_id == "test"
    assert color.timestamp.seconds == int(frame.stamp)  # google.protobuf.Timestamp
    cal = got["/test/calibration"][-1]
    k = frame.intrinsics
    assert list(cal.K) == pytest.approx([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1])
    assert (cal.width, cal.height, len(cal.P)) == (k.width, k.height, 12)
    tf = got["/tf"][-1]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "test")
    assert (tf.translation.x, tf.translation.y, tf.translation.z) == pytest.approx(
        np.asarray(frame.pose)[:3, 3]
    )
    props = got["/test/proposals"][-1]
    assert len(props.points) == len(props.texts) == len(pset.proposals) > 0
    x0, y0, x1, y1 = pset.proposals[0].box
    assert [(p.x, p.y) for p in props.points[0].points] == [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    det = got["/test/detections"][-1]
    assert [t.text for t in det.texts] == [f"{r.class_name} {r.probability:.2f}" for r in sem.results]
    assert {t.text.split()[0] for t in det.texts} <= set(CLASSES)
    img = got["/test/semantic"][-1]
    a = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3)
    assert a[np.asarray(sem.label_map) > 0].any() and img.encoding == "rgb8"
    cloud = got["/test/semantic_cloud"][-1]
    assert cloud.frame_id == "world"  # the frame had a pose
    assert [f.name for f in cloud.fields][:3] == ["x", "y", "z"] and "confidence" in [
        f.name for f in cloud.fields
    ]
    assert len(cloud.data) == cloud.point_stride * len(sem.cloud)
    xyz = np.frombuffer(cloud.data, np.float32).reshape(len(sem.cloud), cloud.point_stride // 4)[:, :3]
    assert np.allclose(xyz, sem.cloud[:, :3])


def test_export_foxglove_channels_validate_against_foxglove_schemas(recording, tmp_path):
    out = tmp_path / "fox.mcap"
    counts = export_foxglove(recording, out)
    assert counts["/test/color"] == 2 and counts["/test/semantic_cloud"] == 2
    check(out, recording)
    # the weaksight channels are kept unchanged beside the Foxglove ones
    a = [(m.topic, m.data) for m in iter_messages(recording)]
    assert [(m.topic, m.data) for m in iter_messages(out) if not m.topic.startswith("/")] == a
    with pytest.raises(ValueError, match="overwrite"):
        export_foxglove(out, out)


def test_record_with_foxglove_adds_the_channels_live(recording, tmp_path):
    from common.recorder import Recorder
    from weaksight.foxglove_export import FoxgloveConverter

    net = MemoryNetwork()
    out = tmp_path / "live_fox.mcap"
    rec = Recorder(
        MemoryBus(network=net), out, ["weaksight/cam/*/*"], status_s=None, converter=FoxgloveConverter()
    )
    rec.start()
    bus = MemoryBus(network=net)
    pubs = {}
    for m in iter_messages(
        recording, ["**/cam/**"]
    ):  # publish the recorded messages again, as the services did
        msg = m.decode()
        if m.topic not in pubs:
            pubs[m.topic] = bus.publisher(m.topic, type(msg), Delivery.RELIABLE)
        pubs[m.topic].put(msg)
    stop = threading.Event()
    t = threading.Thread(target=rec.run, args=(stop,))
    t.start()
    wait_until(lambda: not rec.queue.items, 60, what="the queue drained")
    stop.set()
    t.join()
    check(out, recording)


def test_quaternion_of_a_rotation():
    c, s = np.cos(0.5), np.sin(0.5)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert rotation_to_quaternion(rz) == pytest.approx((0, 0, np.sin(0.25), np.cos(0.25)))
    flip = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x: the trace is negative
    assert rotation_to_quaternion(flip) == pytest.approx((1, 0, 0, 0))


def test_export_cli(recording, tmp_path):
    import typer
    from typer.testing import CliRunner

    from weaksight.foxglove_export import register

    app = typer.Typer()
    register(app)
    out = tmp_path / "cli_fox.mcap"
    res = CliRunner().invoke(app, ["export", "foxglove", str(recording), str(out)])
    assert res.exit_code == 0, res.output
    assert "/test/semantic_cloud: 2" in res.output and out.exists()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nope")
    res = CliRunner().invoke(app, ["export", "foxglove", str(bad), str(tmp_path / "o.mcap")])
    assert res.exit_code == 2 and "not an MCAP file" in " ".join(res.output.split())
