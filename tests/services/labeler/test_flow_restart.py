"""End to end over Zenoh with a real labeler process: the segmenter's outbox and the labeler's start-up
resume lose nothing across a kill -9 (issue 15, item 4).

The test process hosts the bus, a segmenter node and (after the restart) a feature server; the labeler is
its own OS process, SIGKILLed mid-stream and started again on the same store. Before the kill no recognizer
answers, so every proposal the first labeler stored is still waiting for features when it dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures.net import free_port, loopback_config, unique_prefix, wait_until
from fixtures.paths import REPO_ROOT

from common.bus import Delivery, ZenohBus
from common.messages import Ack, FeatureReply, FeatureRequest, Frame, ServiceStatus
from services.segmenter.node import SegmenterNode, SegmenterNodeConfig
from synth.testscenes import render, tabletop_scene

ROOT = REPO_ROOT
LABELER = """
import sys
from pathlib import Path
from common.bus import BusConfig, ZenohBus
from services.labeler.node import LabelerConfig, LabelerNode
bus = ZenohBus(BusConfig(connect=[sys.argv[2]], multicast_scouting=False, prefix=sys.argv[3]))
cfg = LabelerConfig(store=Path(sys.argv[1]), web=False, durability="normal", instance="e2e",
                    recognizer="fake", feature_timeout_s=3)
LabelerNode(bus, cfg).run()
"""


def start_labeler(store: Path, endpoint: str, prefix: str) -> subprocess.Popen:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-c", LABELER, str(store), endpoint, prefix],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


@pytest.mark.timeout(240)
def test_kill_9_of_the_labeler_mid_stream_loses_no_set_and_every_proposal_gets_features(tmp_path):
    endpoint, prefix = f"tcp/127.0.0.1:{free_port()}", unique_prefix()
    bus = ZenohBus(loopback_config(listen=[endpoint], prefix=prefix))
    frame, _ = render(tabletop_scene(4, seed=3), width=320, height=240, noise_m=0.001)
    seg = SegmenterNode(
        bus,
        SegmenterNodeConfig(
            instance="seg",
            camera=frame.camera_id,
            queue_depth=16,
            outbox=tmp_path / "outbox",
            resend_after_s=1.0,
        ),
    )
    seg.run_in_thread()
    frames = bus.publisher(bus.keys.frame(frame.camera_id), Frame, Delivery.LATEST)
    store = tmp_path / "store"
    proc = start_labeler(store, endpoint, prefix)
    stop_features = None
    try:
        alive = lambda: bool(bus.alive(bus.keys.alive("labeler", "e2e"), 0.5))  # noqa: E731
        wait_until(alive, 90, 0.2, what="the labeler up")
        seq = 0

        def stream(n: int) -> None:
            nonlocal seq
            for _ in range(n):
                frames.put(frame.model_copy(update={"seq": seq}))
                seq += 1
                time.sleep(0.25)  # 4 fps

        stream(4)
        wait_until(lambda: seg.counters["frames"] >= 4, 30, what="4 frames segmented")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        stream(4)  # published while the labeler is down
        proc = start_labeler(store, endpoint, prefix)
        wait_until(alive, 90, 0.2, what="the labeler up again")

        def answer(req):  # a recognizer's reply shape, any crop size: 8 RGB + 8 depth values per crop
            m = req.msg
            rgb, dep = (
                m.rgb_crops.reshape(len(m.rgb_crops), -1),
                m.depth_crops.reshape(len(m.depth_crops), -1),
            )
            f = np.concatenate([rgb[:, :8], dep[:, :8]], 1).astype(np.float16)
            return FeatureReply(
                request_id=m.request_id, model_version="e2e-v1", features=f, block_dims=(8, 8)
            )

        stop_features = bus.serve(bus.keys.features("fake"), answer, FeatureRequest)
        stream(2)
        wait_until(lambda: seg.counters["frames"] == 10, 30, what="every frame segmented")
        wait_until(lambda: seg.outbox.stats()["pending"] == 0, 60, 0.2, what="the outbox drained")

        def report() -> dict:
            return bus.request_one(bus.keys.labeler_api("report"), None, Ack, 10).data

        published = int(seg.counters["proposals"])
        assert published > 0
        wait_until(lambda: report()["n_proposals"] == published, 30, 0.2, what="every proposal stored")
        wait_until(lambda: report()["features_missing"] == 0, 60, 0.5, what="every proposal with features")
        st = bus.request_one(bus.keys.status("labeler", "e2e"), None, ServiceStatus, 10)
        assert st.counters["features_resumed"] > 0  # the dead labeler's waiting proposals, from the store
        out = seg.outbox.stats()
        assert out["resent"] > 0 and out["overflow"] == 0 and out["refused"] == 0, (out, seg.counters)
    finally:
        if stop_features is not None:
            stop_features()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
        seg.stop()
        time.sleep(0.3)
        bus.close()
