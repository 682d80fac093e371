"""`weaksight view`: the Rerun recording of a weaksight run holds the expected entities (read back with Rerun's
own reader), and `weaksight view --web` serves a web viewer whose canvas renders in headless Debian Chromium."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures.net import free_port, wait_until
from fixtures.paths import REPO_ROOT
from fixtures.recording import CLASSES, make_recording

ROOT = REPO_ROOT
CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return make_recording(tmp_path_factory.mktemp("view") / "run.mcap", n_frames=2)


def _columns(rrd: Path) -> dict[str, dict[str, list]]:
    """entity path -> column name -> values over every chunk, through rerun's own RRD reader."""
    import rerun as rr

    out: dict[str, dict[str, list]] = {}
    for chunk in rr.chunk.RrdReader(rrd).stream():
        rb = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for i, name in enumerate(rb.schema.names):
            col = rb.column(i)
            if str(col.type).startswith(("timestamp", "duration")):  # nanoseconds: keep them as ints
                col = col.cast("int64")
            cols.setdefault(name, []).extend(col.to_pylist())
    return out


def test_rrd_holds_frames_proposals_semantics_cloud_and_status(recording, tmp_path):
    from weaksight.view import RerunLogger, open_recording, view_recording

    rrd = tmp_path / "run.rrd"
    rec, url = open_recording(rrd, web=False, web_port=0, grpc_port=0, spawn=False)
    assert url == ""
    n = view_recording([recording], RerunLogger(rec))
    rec.flush()
    rec.disconnect()
    assert n == 2 * 4  # frame, proposals, semantic, status per frame
    cols = _columns(rrd)
    img = "/world/test/image"
    for ent, comp in [
        ("/world/test", "Transform3D:translation"),
        (img, "Pinhole:image_from_camera"),
        (f"{img}/rgb", "Image:buffer"),
        (f"{img}/depth", "DepthImage:meter"),
        (f"{img}/proposals", "SegmentationImage:buffer"),
        (f"{img}/proposals/boxes", "Boxes2D:half_sizes"),
        (f"{img}/semantic", "SegmentationImage:buffer"),
        (f"{img}/semantic", "AnnotationContext:context"),
        (f"{img}/semantic/detections", "Boxes2D:labels"),
        (f"{img}/confidence", "Image:buffer"),
        ("/world/semantic_cloud/test", "Points3D:positions"),
        ("/status/segmenter/seg0/messages_in", "Scalars:scalars"),
        ("/status/segmenter/seg0/frames", "Scalars:scalars"),
    ]:
        assert comp in cols.get(ent, {}), f"{ent} has no {comp}: {sorted(cols.get(ent, {}))}"
    # camera data sits on the capture and seq timelines, status counters on log time
    assert cols[f"{img}/rgb"]["seq"] == [0, 1]
    assert [v[0] for v in cols["/status/segmenter/seg0/messages_in"]["Scalars:scalars"]] == [1.0, 2.0]
    labels = cols[f"{img}/semantic/detections"]["Boxes2D:labels"][0]
    assert labels and all(lab.split()[0] in CLASSES and lab.endswith("0.80") for lab in labels)
    ctx = cols[f"{img}/semantic"]["AnnotationContext:context"][0]
    names = {c["class_description"]["info"]["label"] for c in ctx[0]}
    assert set(CLASSES) <= names
    # the semantic cloud is in the world frame: the fixture's camera sits at (0.1, -0.2, 1.0)
    pts = np.array(cols["/world/semantic_cloud/test"]["Points3D:positions"][0])
    assert pts.shape[1] == 3 and len(pts) > 0


def _canvas_has_pixels(page) -> bool:
    import io

    from PIL import Image

    try:  # the whole page (the canvas fills it): an element screenshot waits for a still canvas, forever
        png = page.screenshot(timeout=60_000)
    except Exception:  # noqa: BLE001 - a slow software rasteriser under load: try again
        return False

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float32)
    return a.std() > 5.0 and len(np.unique(a.reshape(-1, 3)[::97], axis=0)) > 8


@pytest.mark.slow  # a software-rendered WebGL viewer: a minute or more on a busy 2-core machine
@pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Debian chromium is not installed (apt install chromium)"
)
def test_web_viewer_canvas_renders_in_headless_chromium(recording, tmp_path):
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright

    web_port, grpc_port = free_port(), free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "weaksight.view", str(recording), "--web"]
        + ["--web-port", str(web_port), "--grpc-port", str(grpc_port)],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = ""
        assert proc.stderr is not None
        for line in proc.stderr:
            if "web viewer at" in line:
                url = line.split(" at ", 1)[1].split()[0]
                break
        assert url.startswith(f"http://127.0.0.1:{web_port}/"), url
        args = [
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
        ]
        args += ["--disable-sync", "--no-first-run", "--enable-unsafe-swiftshader"]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=args)
            try:
                page = browser.new_page(viewport={"width": 1024, "height": 700})
                logs: list[str] = []
                page.on("console", lambda m: logs.append(m.text))
                page.goto(url, timeout=120_000)
                page.wait_for_selector("canvas.visible", timeout=240_000)
                renderer = ""
                try:
                    wait_until(
                        lambda: any("wgpu adapter" in x for x in logs), 120, every=0.5, what="a renderer"
                    )
                    renderer = next(x for x in logs if "wgpu adapter" in x)
                except AssertionError:
                    pass
                if not renderer:
                    pytest.skip(
                        "Rerun's web viewer found no WebGPU/WebGL2 adapter in headless Chromium without a GPU; "
                        "the .rrd contents are checked by test_rrd_holds_frames_proposals_semantics_cloud_and_status"
                    )
                wait_until(lambda: _canvas_has_pixels(page), 180, every=2.0, what="a non-blank canvas")
                page.screenshot(path=str(tmp_path / "viewer.png"))
            finally:
                browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_view_cli_rejects_a_file_that_is_not_a_recording(tmp_path):
    import typer
    from typer.testing import CliRunner

    from weaksight.view import register

    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)  # two commands, so `view` is a sub-command as in `weaksight view`
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    res = CliRunner().invoke(app, ["view", str(bad), "--save", str(tmp_path / "x.rrd")])
    assert res.exit_code == 2 and "not an MCAP file" in " ".join(res.output.split())  # rich wraps lines


def test_live_view_from_the_bus_logs_streams_and_status(recording, tmp_path):
    import threading

    from common.bus import Delivery, MemoryBus, MemoryNetwork
    from common.messages import ServiceStatus
    from common.recording import iter_messages
    from weaksight.view import RerunLogger, open_recording, view_live

    net = MemoryNetwork()
    bus = MemoryBus(network=net)
    stop_status = bus.serve(
        bus.keys.status("segmenter", "seg9"),
        lambda _r: ServiceStatus(service="segmenter", instance="seg9", messages_in=7),
    )
    rrd = tmp_path / "live.rrd"
    rec, _ = open_recording(rrd, web=False, web_port=0, grpc_port=0, spawn=False)
    logger = RerunLogger(rec)
    stop = threading.Event()
    t = threading.Thread(target=view_live, args=(MemoryBus(network=net), logger, "*", stop, 0.05))
    t.start()
    try:
        wait_until(lambda: len(net.subs) >= 3, 10, what="the viewer's subscriptions")
        msgs = [m for m in iter_messages(recording, ["**/cam/**"])]
        pubs = {}
        for m in msgs[:3]:  # one frame, its proposals and its semantic result, as the services publish them
            msg = m.decode()
            pubs.setdefault(m.topic, bus.publisher(m.topic, type(msg), Delivery.RELIABLE)).put(msg)
        want = ["world/test/image/rgb", "world/test/image/proposals", "world/test/image/semantic/detections"]
        wait_until(lambda: all(logger.counts.get(w) for w in want), 30, what="the live streams logged")
        wait_until(lambda: logger.counts.get("status/segmenter/seg9/messages_in"), 10, what="a status logged")
    finally:
        stop.set()
        t.join(10)
        stop_status()
    rec.flush()
    rec.disconnect()
    cols = _columns(rrd)
    assert [v[0] for v in cols["/status/segmenter/seg9/messages_in"]["Scalars:scalars"]][0] == 7.0
