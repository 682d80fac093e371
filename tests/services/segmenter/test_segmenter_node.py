"""Segmenter node on the in-memory bus: one ProposalSet per processed frame, keep-newest with skip counting,
bad frames answered with an error set, the status queryable, the outbox (kept until acked, resent through
ingest when not); plus the CLI's `once` command."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fixtures.net import wait_until
from typer.testing import CliRunner

from common.bus import Delivery, MemoryBus, MemoryNetwork
from common.dataset import Intrinsics, Manifest, VideoFrame, VideoWriter
from common.messages import Ack, ProposalAck, ProposalSet, ServiceStatus
from services.segmenter.cli import app
from services.segmenter.node import SegmenterNode, SegmenterNodeConfig
from synth.testscenes import render, tabletop_scene

W, H = 480, 270


@pytest.fixture(scope="module")
def scene():
    return render(tabletop_scene(4, seed=3), width=W, height=H, noise_m=0.001)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """The node's default outbox folder (relative) lands in the test's own folder."""
    monkeypatch.chdir(tmp_path)


def start(net: MemoryNetwork, **over) -> SegmenterNode:
    node = SegmenterNode(MemoryBus(network=net), SegmenterNodeConfig(instance="seg0", camera="test", **over))
    node.run_in_thread()
    return node


def collect(sub, n: int, timeout: float = 30.0) -> list[ProposalSet]:
    out: list[ProposalSet] = []
    deadline = time.time() + timeout
    while len(out) < n and time.time() < deadline:
        m = sub.recv(0.2)
        if m is not None:
            out.append(m)
    return out


def test_node_publishes_one_set_per_frame(scene, memory_network, memory_bus):
    frame, inst = scene
    node = start(memory_network)
    bus = memory_bus
    try:
        sub = bus.subscribe(bus.keys.proposals("test"), ProposalSet, Delivery.RELIABLE)
        pub = bus.publisher(bus.keys.frame("test"), type(frame), Delivery.LATEST)
        for seq in range(3):
            pub.put(frame.model_copy(update={"seq": seq}))
            got = collect(sub, 1)
            assert len(got) == 1 and got[0].seq == seq
            assert got[0].status == "ok" and len(got[0].proposals) == inst.max()
            assert got[0].timings_ms["total"] > 0
        # a frame whose depth does not match its size is refused at decode, counted, and the node goes on
        bad = frame.model_copy(update={"seq": 9, "depth": frame.depth[:100]})
        pub.put(bad)
        assert collect(sub, 1) == []
        pub.put(frame.model_copy(update={"seq": 10}))
        assert collect(sub, 1)[0].status == "ok"
        status = bus.request_one(bus.keys.status("segmenter", "seg0"), None, ServiceStatus, timeout=5)
        assert status.counters["frames"] == 4 and status.rejected == 1 and status.errors >= 1
        assert status.rejected_reasons == {"Frame.depth": 1}
    finally:
        node.stop()


def test_node_keeps_newest_and_counts_skipped(scene, memory_network, memory_bus):
    frame, _ = scene
    node = start(memory_network)
    bus = memory_bus
    try:
        sub = bus.subscribe(bus.keys.proposals("test"), ProposalSet, Delivery.RELIABLE)
        pub = bus.publisher(bus.keys.frame("test"), type(frame), Delivery.LATEST)
        n = 30
        for seq in range(n):  # far faster than the node can work
            pub.put(frame.model_copy(update={"seq": seq}))
        got: list[ProposalSet] = []
        deadline = time.time() + 20
        while time.time() < deadline and not (got and got[-1].seq == n - 1):
            m = sub.recv(0.2)
            if m is not None:
                got.append(m)
        seqs = [g.seq for g in got]
        assert seqs == sorted(seqs) and seqs[-1] == n - 1  # the newest frame is always processed
        assert len(got) < n
        wait_until(lambda: node.skipped + len(got) >= n, 5, what="every frame processed or skipped")
        assert node.skipped + len(got) == n  # every frame is either processed or counted as skipped
    finally:
        node.stop()


def test_reliable_frames_are_all_segmented_in_order(scene, memory_network, memory_bus):
    """frame_delivery=reliable (ingesting recorded videos): a burst far beyond queue_depth waits, spilled to
    disk past the memory queue, and every frame gets its set, in order; none is skipped."""
    frame, _ = scene
    node = start(memory_network, frame_delivery="reliable", queue_depth=2)
    bus = memory_bus
    try:
        sub = bus.subscribe(bus.keys.proposals("test"), ProposalSet, Delivery.RELIABLE)
        pub = bus.publisher(bus.keys.frame("test"), type(frame), Delivery.RELIABLE)
        n = 12
        for seq in range(n):  # far faster than the node can work
            pub.put(frame.model_copy(update={"seq": seq}))
        got = collect(sub, n, timeout=60)
        assert [g.seq for g in got] == list(range(n))
        assert node.skipped == 0
    finally:
        node.stop()


def test_outbox_keeps_a_set_until_acked_and_resends_it_through_ingest(scene, memory_network, memory_bus):
    frame, _ = scene
    node = start(memory_network, resend_after_s=0.3)
    bus = memory_bus
    ingested: list[ProposalSet] = []
    try:
        sub = bus.subscribe(bus.keys.proposals("test"), ProposalSet, Delivery.RELIABLE)
        pub = bus.publisher(bus.keys.frame("test"), type(frame), Delivery.LATEST)
        pub.put(frame.model_copy(update={"seq": 0}))
        assert collect(sub, 1)[0].set_id and node.outbox.stats()["pending"] == 0  # no labeler yet: not kept
        assert node.counters["outbox_waiting"] == 1 and not node.outbox.armed
        bus.token(bus.keys.alive("labeler", "l1"))  # a labeler appears: from now on every set is kept
        time.sleep(1.0)  # the node looks for one at most once a second
        pub.put(frame.model_copy(update={"seq": 1}))
        first = collect(sub, 1)[0]
        assert node.outbox.armed and node.outbox.stats()["pending"] == 1
        acks = bus.publisher(bus.keys.proposal_acks("test"), ProposalAck)
        acks.put(ProposalAck(set_ids=[first.set_id]))
        wait_until(lambda: node.outbox.stats()["pending"] == 0, 5, what="the ack processed")

        # nobody acks the next one: it comes again through the labeler's ingest request
        bus.serve(
            bus.keys.labeler_api("ingest"),
            lambda req: (ingested.append(req.msg), Ack(ok=True))[1],
            ProposalSet,
        )
        pub.put(frame.model_copy(update={"seq": 2}))
        second = collect(sub, 1)[0]
        wait_until(lambda: node.outbox.stats()["resent"] == 1, 10, what="the set resent")
        assert [p.set_id for p in ingested] == [second.set_id] and len(ingested[0].proposals) > 0
        st = bus.request_one(bus.keys.status("segmenter", "seg0"), None, ServiceStatus, timeout=5)
        assert st.counters["outbox.pending"] == 0 and st.counters["outbox.acked"] == 2  # stream + resend
        assert st.counters["outbox.resent"] == 1
    finally:
        node.stop()


def test_cli_once_writes_an_overlay(tmp_path, scene):
    frame, inst = scene
    k = frame.intrinsics
    vdir = tmp_path / "video"
    with VideoWriter(
        vdir, Intrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy), Manifest(camera_id="test")
    ) as w:
        w.write(VideoFrame(0, frame.color, frame.depth, instance=inst))
    out = tmp_path / "o.png"
    res = CliRunner().invoke(app, ["once", str(vdir), "--out", str(out)])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output.strip().splitlines()[-1])
    assert info["status"] == "ok" and info["proposals"] == inst.max()
    import cv2

    img = cv2.imread(str(out))
    assert img.shape == (H, W, 3) and not np.array_equal(img[..., ::-1], frame.color)
    bad = CliRunner().invoke(app, ["once", str(vdir), "--frame", "5"])
    assert bad.exit_code == 2 and "--frame" in bad.output
