"""Bridge -> subscriber across two OS processes on loopback (explicit tcp/127.0.0.1 endpoints, no scouting)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fixtures.net import free_port, unique_prefix, wait_until
from transport_helpers import bridge_args, listen_config, spawn

from common.bus import Delivery, ZenohBus
from common.messages import Frame, ServiceStatus
from services.bridge.core import open_source

SOURCE = "synthetic:frames=3,width=160,height=120,objects=2"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("codecs", [(), ("--color-codec", "png", "--depth-codec", "png")], ids=["raw", "png"])
def test_bridge_process_to_subscriber(codecs):
    port, prefix = free_port(), unique_prefix()
    with ZenohBus(listen_config(port, prefix)) as bus:
        sub = bus.subscribe(bus.keys.frame("cam7"), Frame, Delivery.RELIABLE, depth=16)
        proc = spawn(
            bridge_args(
                port,
                prefix,
                "--source",
                SOURCE,
                "--camera-id",
                "cam7",
                "--rate",
                "0",
                "--delivery",
                "reliable",
                "--loop",
                "--max-frames",
                "7",
                "--wait-subscriber",
                "20",
                *codecs,
            )
        )
        got = []
        deadline = time.monotonic() + 90
        while len(got) < 7 and time.monotonic() < deadline:
            env = sub.recv_envelope(0.5)
            if env is not None:
                got.append(env)
            elif proc.poll() is not None:
                # the bridge is gone: whatever is still in flight gets a few more seconds
                deadline = min(deadline, time.monotonic() + 5)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
    assert [e.msg.seq for e in got] == list(range(7)), out
    assert [e.seq for e in got] == list(range(7))  # the publisher's attachment seq, for loss counting
    assert sub.stats.lost == sub.stats.dropped == sub.stats.decode_errors == 0
    # what arrived is bit for bit what the source makes in-process (raw and png are lossless)
    expected = list(open_source(SOURCE, camera_id="cam7", loop=True, max_frames=7))
    for env, ref in zip(got, expected, strict=True):
        f = env.msg
        assert f.camera_id == "cam7" and f.source == SOURCE and f.frame_index == ref.frame_index
        assert f.intrinsics == ref.intrinsics and f.depth_scale == ref.depth_scale
        assert np.array_equal(f.color, ref.color) and np.array_equal(f.depth, ref.depth)
        assert np.allclose(f.pose, ref.pose)


@pytest.mark.timeout(120)
def test_bridge_status_and_liveliness_across_processes():
    port, prefix = free_port(), unique_prefix()
    with ZenohBus(listen_config(port, prefix)) as bus:
        sub = bus.subscribe(bus.keys.frame("camS"), Frame, Delivery.LATEST, depth=1)
        proc = spawn(
            bridge_args(
                port,
                prefix,
                "--source",
                SOURCE,
                "--camera-id",
                "camS",
                "--rate",
                "20",
                "--loop",
                "--instance",
                "b1",
                "--set",
                "exit_when_done=false",
            )
        )
        try:
            assert sub.recv(60) is not None, "no frame from the bridge process"
            alive = bus.alive(bus.keys.alive("bridge", "*"), timeout=2.0)
            assert alive == [f"{prefix}/alive/bridge/b1"]
            time.sleep(0.5)
            st = bus.request_one(bus.keys.status("bridge", "b1"), None, ServiceStatus, timeout=5)
            assert st.service == "bridge" and st.state == "running" and st.pid == proc.pid
            assert st.messages_out >= 2 and st.counters["frames"] == st.messages_out
            assert st.config["source"] == SOURCE and st.config["camera_id"] == "camS"
        finally:
            proc.terminate()  # SIGTERM: graceful stop
            out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
        wait_until(lambda: bus.alive(bus.keys.alive("bridge", "*"), timeout=0.5) == [], 5, what="token gone")
