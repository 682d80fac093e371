"""`weaksight tap`: decode any stream by its encoding, summarise arrays, count rates; unknown payloads as bytes."""

from __future__ import annotations

import io
import json
import threading

import numpy as np
import typer
from fixtures.net import free_port, wait_until
from rich.console import Console
from typer.testing import CliRunner

from common.bus import BusConfig, Delivery, ZenohBus
from common.codec import Codec, encoding_for
from common.messages import Ack, CameraIntrinsics, Frame
from weaksight import ops


def _frame(seq: int = 3) -> Frame:
    rng = np.random.default_rng(seq)
    return Frame(
        camera_id="cam0",
        seq=seq,
        intrinsics=CameraIntrinsics(width=64, height=48, fx=50, fy=50, cx=32, cy=24),
        color=rng.integers(10, 200, (48, 64, 3), dtype=np.uint8),
        depth=np.full((48, 64), 1234, np.uint16),
    )


def test_describe_sample_decodes_by_encoding() -> None:
    codec = Codec("png", "png")
    f = _frame()
    info = ops.describe_sample("weaksight/cam/cam0/frame", codec.encode(f), encoding_for(Frame), codec)
    msg = info["message"]
    assert info["kind"] == "Frame" and msg["camera_id"] == "cam0" and msg["seq"] == 3
    assert msg["depth"] == "ndarray(shape=[48, 64], dtype=uint16, min=1234, max=1234)"
    assert msg["color"].startswith("ndarray(shape=[48, 64, 3], dtype=uint8")
    assert msg["intrinsics"]["fx"] == 50.0
    # a kind this reader does not know, a corrupt payload, and bytes with no weaksight encoding
    assert (
        "unknown message kind"
        in ops.describe_sample("k", b"x", "application/msgpack;weaksight/Nope/1", codec)["error"]
    )
    assert "not valid msgpack" in ops.describe_sample("k", b"\xc1\xc1", encoding_for(Frame), codec)["error"]
    raw = ops.describe_sample("k", b"\x00" * 17, "zenoh/bytes", codec)
    assert raw["bytes"] == 17 and "message" not in raw and "error" not in raw
    assert ops.describe_sample("k", b"hello", "text/plain", codec)["text"] == "hello"


def test_summarise_cuts_long_lists() -> None:
    s = ops.summarise({"xs": list(range(100)), "a": np.zeros((0, 3), np.float32), "b": b"abc"})
    assert len(s["xs"]) == 7 and "94 more (100 in all)" in s["xs"][-1]
    assert s["a"] == "ndarray(shape=[0, 3], dtype=float32)" and s["b"] == "<3 bytes>"


def _tap_endpoints() -> tuple[ZenohBus, ZenohBus]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    pub_bus = ZenohBus(BusConfig(listen=[ep], multicast_scouting=False))
    tap_bus = ZenohBus(BusConfig(mode="client", connect=[ep], multicast_scouting=False))
    return pub_bus, tap_bus


def test_tap_stream_prints_and_counts() -> None:
    pub_bus, tap_bus = _tap_endpoints()
    try:
        frames = pub_bus.publisher(pub_bus.keys.frame("cam0"), Frame, Delivery.LATEST)
        acks = pub_bus.publisher("weaksight/test/ack", Ack)
        buf = io.StringIO()
        out = Console(file=buf, width=200)
        result: dict = {}
        t = threading.Thread(
            target=lambda: result.update(
                rates=ops.tap_stream(tap_bus, "weaksight/**", count=4, out=out, duration=30)
            )
        )
        t.start()
        wait_until(lambda: frames.matching(), what="tap subscribed")
        stop = threading.Event()
        while t.is_alive() and not stop.wait(0.05):
            frames.put(_frame())
            acks.put(Ack(ok=True, detail="x"))
            pub_bus.session.put("weaksight/test/raw", b"\x01\x02\x03")
        t.join(10)
        text = buf.getvalue()
        assert "weaksight/cam/cam0/frame  Frame" in text
        assert "depth: ndarray(shape=[48, 64], dtype=uint16, min=1234, max=1234)" in text
        assert "weaksight/test/ack  Ack" in text and "detail: x" in text
        assert text.count("\n---\n") == 4
        rates = result["rates"]
        assert (
            rates["weaksight/cam/cam0/frame"].kind == "Frame" and rates["weaksight/cam/cam0/frame"].count >= 1
        )
    finally:
        tap_bus.close()
        pub_bus.close()


def test_tap_cli_json_and_hz() -> None:
    pub_bus, tap_bus = _tap_endpoints()
    tap_bus.close()  # the CLI opens its own session
    ep = pub_bus.config.listen[0]
    app = typer.Typer()
    ops.register(app)
    try:
        frames = pub_bus.publisher(pub_bus.keys.frame("cam0"), Frame, Delivery.LATEST)
        res: dict = {}
        args = ["--connect", ep, "--mode", "client", "--no-multicast"]

        def run(extra: list[str]) -> None:
            res["r"] = CliRunner(env={"COLUMNS": "200"}).invoke(
                app, ["tap", "weaksight/cam/*/frame", *extra, *args]
            )

        for extra in (["--json", "--count", "2"], ["--hz", "--count", "20", "--window", "2"]):
            t = threading.Thread(target=run, args=(extra,))
            t.start()
            seq = 0
            while t.is_alive():
                frames.put(_frame(seq % 7))
                seq += 1
                t.join(0.02)
            r = res["r"]
            assert r.exit_code == 0, r.output
            if "--json" in extra:
                lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
                assert (
                    len(lines) == 2
                    and lines[0]["kind"] == "Frame"
                    and lines[0]["message"]["camera_id"] == "cam0"
                )
                assert lines[1]["seq"] > lines[0]["seq"] >= 0 and lines[0]["latency_ms"] >= 0
            else:
                row = next(x for x in r.stdout.splitlines() if "weaksight/cam/cam0/frame" in x)
                cells = [c.strip() for c in row.strip("│┃ ").split("│")]
                assert cells[1] == "Frame" and float(cells[2]) > 0 and int(cells[5]) >= 20  # kind, Hz, count
    finally:
        pub_bus.close()
