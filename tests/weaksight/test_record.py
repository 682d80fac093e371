"""Record and replay: a short live run over Zenoh recorded to MCAP, read back with the mcap library alone,
replayed through a fresh segmenter (same masks); kill -9 leaves a readable file; SIGTERM a complete one;
rotation, replay options."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from fixtures.net import free_port, wait_until
from fixtures.paths import REPO_ROOT
from fixtures.recording import make_recording, scene_frame
from mcap.reader import make_reader

from common.bus import BusConfig, Delivery, MemoryBus, MemoryNetwork, ZenohBus
from common.messages import MESSAGE_TYPES, SCHEMA_VERSION, Frame, ProposalSet
from common.recorder import Recorder
from common.recording import META_RUN, META_SUMMARY, iter_messages, message_schema, read_info
from services.segmenter.core import SegmenterConfig
from services.segmenter.node import SegmenterNode, SegmenterNodeConfig
from weaksight.replay import FRAMES, ReplayOptions, parse_remap, remap_key, replay

ROOT = REPO_ROOT
N_FRAMES = 4
SEG = SegmenterConfig(time_budget_ms=120_000)  # no frame may time out under CI load: replay must be exact


def zbus(listen: int | None = None, connect: int | None = None, prefix: str = "weaksight") -> ZenohBus:
    return ZenohBus(
        BusConfig(
            listen=[f"tcp/127.0.0.1:{listen}"] if listen else [],
            connect=[f"tcp/127.0.0.1:{connect}"] if connect else [],
            multicast_scouting=False,
            prefix=prefix,
        )
    )


def segmenter(bus, camera: str = "test") -> SegmenterNode:
    node = SegmenterNode(
        bus, SegmenterNodeConfig(instance="seg0", camera=camera, queue_depth=64, segmenter=SEG, outbox=None)
    )
    node.run_in_thread()
    return node


def proposals_by_seq(path: Path) -> dict[int, ProposalSet]:
    return {(ps := m.decode()).seq: ps for m in iter_messages(path, ["**/proposals"])}


def assert_same_proposals(a: ProposalSet, b: ProposalSet) -> None:
    assert a.status == b.status and len(a.proposals) == len(b.proposals) > 0
    for x, y in zip(a.proposals, b.proposals, strict=True):
        assert x.proposal_id == y.proposal_id and x.box == y.box and x.num_points == y.num_points
        assert x.mask.size == y.mask.size and (x.mask.counts == y.mask.counts).all()
        assert (x.rgb_crop == y.rgb_crop).all() and (x.depth_crop == y.depth_crop).all()


def record_live(path: Path, feed, expect_sets: int, camera: str = "test") -> Recorder:
    """A segmenter and a recorder on their own Zenoh sessions; `feed(bus)` publishes from a third one."""
    port = free_port()
    rbus = zbus(listen=port)
    sbus, pbus = zbus(connect=port), zbus(connect=port)
    node = segmenter(sbus, camera)
    rec = Recorder(rbus, path, ["weaksight/cam/*/*"], status_s=0.3)
    rec.start()
    stop = threading.Event()
    t = threading.Thread(target=rec.run, args=(stop,))
    t.start()
    try:
        wait_until(lambda: rbus.alive(rbus.keys.alive("segmenter", "*")), 20, what="the segmenter's token")
        feed(pbus)

        def n_sets() -> bool:
            f = rec._file
            st = f.stats.get(f"weaksight/cam/{camera}/proposals") if f is not None else None
            return st is not None and st.messages >= expect_sets

        wait_until(n_sets, 120, what=f"{expect_sets} proposal sets recorded")
        wait_until(lambda: any("status" in k for k in rec.stats), 20, what="a status reply recorded")
    finally:
        stop.set()
        t.join(30)
        node.stop()
        for b in (pbus, sbus, rbus):
            b.close()
    return rec


def test_round_trip_live_run_read_by_mcap_alone_then_replayed(tmp_path):
    frame = scene_frame()
    live = tmp_path / "live.mcap"

    def feed(bus):
        pub = bus.publisher(bus.keys.frame("test"), Frame, Delivery.RELIABLE)
        wait_until(pub.matching, 20, what="subscribers of the frames")
        for i in range(N_FRAMES):
            pub.put(frame.model_copy(update={"seq": i}))

    rec = record_live(live, feed, N_FRAMES)
    totals = rec.totals()
    assert totals["weaksight/cam/test/frame"]["messages"] == N_FRAMES
    assert (
        totals["weaksight/cam/test/frame"]["drops"] == 0 and totals["weaksight/cam/test/frame"]["lost"] == 0
    )

    # --- the mcap library alone, no weaksight code: schemas, channels, messages, metadata, summary ---
    with live.open("rb") as f:
        r = make_reader(f, validate_crcs=True)
        header = r.get_header()
        summary = r.get_summary()
        assert header.profile == "weaksight" and summary is not None
        chans = {c.topic: c for c in summary.channels.values()}
        assert {"weaksight/cam/test/frame", "weaksight/cam/test/proposals"} <= set(chans)
        for c in chans.values():
            sch = summary.schemas[c.schema_id]
            kind = c.metadata["kind"]
            assert c.message_encoding == "msgpack" and sch.encoding == "jsonschema"
            assert sch.name == f"weaksight.{kind}"
            assert json.loads(sch.data) == json.loads(json.dumps(message_schema(MESSAGE_TYPES[kind])))
            assert c.metadata["zenoh_encoding"] == f"application/msgpack;weaksight/{kind}/{SCHEMA_VERSION}"
        seqs, kinds = [], set()
        for _sch, ch, msg in r.iter_messages(log_time_order=False):
            u = msgpack.Unpacker(raw=False)  # the header map; large arrays follow it (docs/PROTOCOL.md)
            u.feed(msg.data)
            body = u.unpack()
            assert body["schema_version"] == SCHEMA_VERSION and body["kind"] == ch.metadata["kind"]
            assert msg.publish_time <= msg.log_time + 1_000_000_000  # the sender's clock, same host
            kinds.add(body["kind"])
            if ch.topic.endswith("/frame"):
                seqs.append((body["seq"], msg.sequence))
        assert [s for s, _ in seqs] == list(range(N_FRAMES))
        assert [q for _, q in seqs] == list(range(N_FRAMES))  # bus sequence numbers kept
        assert {"Frame", "ProposalSet", "ServiceStatus"} <= kinds
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert meta[META_RUN]["schema_version"] == str(SCHEMA_VERSION) and meta[META_RUN]["weaksight_version"]
        seg_meta = meta["service/segmenter/seg0"]
        assert json.loads(seg_meta["config"])["segmenter"]["time_budget_ms"] == SEG.time_budget_ms
        per_channel = json.loads(meta[META_SUMMARY]["channels"])
        assert per_channel["weaksight/cam/test/frame"]["messages"] == N_FRAMES
        assert summary.statistics.channel_message_counts[chans["weaksight/cam/test/frame"].id] == N_FRAMES

    # --- replay only the frames into a fresh segmenter, over Zenoh, record its proposals, compare ---
    again = tmp_path / "replayed.mcap"
    stats = {}

    def feed_replay(bus):
        stats.update(replay(bus, [live], ReplayOptions(speed=0, select=[FRAMES], wait_subscribers_s=20)))

    record_live(again, feed_replay, N_FRAMES)
    assert stats["weaksight/cam/test/frame"]["messages"] == N_FRAMES
    want, got = proposals_by_seq(live), proposals_by_seq(again)
    assert set(want) == set(got) == set(range(N_FRAMES))
    for s in want:
        assert_same_proposals(want[s], got[s])
    # the frames themselves are byte-identical
    a = [m.data for m in iter_messages(live, [FRAMES])]
    assert a == [m.data for m in iter_messages(again, [FRAMES])]


def _record_cmd(out: Path, port: int, prefix: str, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "weaksight.record", "-o", str(out), "--connect", f"tcp/127.0.0.1:{port}"]
    cmd += ["--no-multicast", "--prefix", prefix, "--chunk-kb", "64", "--status-every", "0", *extra]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _publish_until(bus, stop: threading.Event, camera: str = "k9") -> list[int]:
    frame = scene_frame()
    pub = bus.publisher(bus.keys.frame(camera), Frame, Delivery.RELIABLE)
    sent = []
    wait_until(pub.matching, 60, what="the recorder's subscription")
    i = 0
    while not stop.is_set():
        pub.put(frame.model_copy(update={"seq": i, "camera_id": camera}))
        sent.append(i)
        i += 1
        stop.wait(0.05)
    return sent


@pytest.mark.parametrize("how", ["kill9", "sigterm"])
def test_recorder_killed_leaves_a_readable_file(tmp_path, how):
    prefix = f"k9{os.getpid()}{how}"
    port = free_port()
    bus = zbus(listen=port, prefix=prefix)
    out = tmp_path / "rec.mcap"
    proc = _record_cmd(out, port, prefix)
    stop = threading.Event()
    sent: list[int] = []
    t = threading.Thread(target=lambda: sent.extend(_publish_until(bus, stop)))
    t.start()
    try:
        # at least 5 frames readable in the file while it is still being written (chunks flushed as they fill)
        wait_until(
            lambda: out.exists() and sum(1 for _ in iter_messages(out)) >= 5,
            120,
            every=0.2,
            what="5 frames on disk",
        )
        proc.send_signal(signal.SIGKILL if how == "kill9" else signal.SIGTERM)
        proc.wait(60)
    finally:
        stop.set()
        t.join()
        bus.close()
        if proc.poll() is None:
            proc.kill()
    msgs = list(iter_messages(out))
    seqs = [m.decode(None).seq for m in msgs]  # every message read back decodes: no torn record
    assert len(seqs) >= 5 and seqs == list(range(len(seqs)))
    info = read_info(out)
    if how == "kill9":
        assert proc.returncode == -signal.SIGKILL and not info.complete
        assert info.metadata[META_RUN]["schema_version"] == str(SCHEMA_VERSION)
    else:
        # SIGTERM: drained, summary written, the mcap reader reads it with its index
        assert proc.returncode == 0 and info.complete, proc.stderr.read() if proc.stderr else ""
        assert info.summary[f"{prefix}/cam/k9/frame"]["messages"] == len(seqs)
        with out.open("rb") as f:
            assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) == len(seqs)


def test_rotation_by_size_writes_complete_files(tmp_path):
    net = MemoryNetwork()
    rec = Recorder(
        MemoryBus(network=net),
        tmp_path / "r.mcap",
        ["weaksight/**"],
        split_bytes=1_000_000,
        status_s=None,
        compression="none",
    )
    rec.start()
    bus = MemoryBus(network=net)
    pub = bus.publisher(bus.keys.frame("c"), Frame, Delivery.LATEST)
    frame = scene_frame()
    for i in range(5):  # ~0.65 MB each, two per file: three files
        pub.put(frame.model_copy(update={"seq": i}))
    stop = threading.Event()
    t = threading.Thread(target=rec.run, args=(stop,))
    t.start()
    wait_until(lambda: not rec.queue.items, 30, what="the queue drained")
    stop.set()
    t.join()
    assert len(rec.files) >= 3 and [p.name for p in rec.files][:2] == ["r_0000.mcap", "r_0001.mcap"]
    seqs = []
    for p in rec.files:
        info = read_info(p)
        assert info.complete and info.metadata[META_RUN]["file_index"] == str(rec.files.index(p))
        seqs += [m.decode().seq for m in iter_messages(p)]
    assert seqs == list(range(5))
    tot = rec.totals()["weaksight/cam/c/frame"]
    assert (tot["messages"], tot["drops"], tot["lost"]) == (5, 0, 0)


def test_recorder_counts_its_own_drops_and_upstream_losses(tmp_path):
    net = MemoryNetwork()
    rec = Recorder(
        MemoryBus(network=net), tmp_path / "d.mcap", ["weaksight/**"], queue_bytes=1, status_s=None
    )
    rec.start()
    bus = MemoryBus(network=net)
    pub = bus.publisher(bus.keys.frame("c"), Frame, Delivery.LATEST)
    frame = scene_frame()
    pub.put(frame)  # the first item always fits
    pub.put(frame.model_copy(update={"seq": 1}))  # the queue is full and nobody writes yet: a recorder drop
    next(pub._seq)  # a sequence number that never reaches anyone: an upstream loss
    pub.put(frame.model_copy(update={"seq": 3}))
    stop = threading.Event()
    stop.set()
    rec.run(stop)
    tot = rec.totals()["weaksight/cam/c/frame"]
    assert tot["drops"] == 2 and tot["lost"] == 1 and tot["messages"] == 1
    assert read_info(tmp_path / "d.mcap").summary["weaksight/cam/c/frame"]["drops_total"] == 2


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return make_recording(tmp_path_factory.mktemp("rec") / "run.mcap", n_frames=3)


def _collect(net: MemoryNetwork, pattern: str) -> list[tuple[str, int, float]]:
    got: list[tuple[str, int, float]] = []

    class Tap:
        def push(self, item):
            got.append((item[0], len(item[1]), time.monotonic()))

        def close(self):
            pass

    net.subs.append((pattern, Tap()))
    return got


def test_replay_select_remap_loop_and_window(recording):
    assert (
        remap_key("weaksight/cam/test/frame", parse_remap(["weaksight/cam/test=lab/cam/x"]))
        == "lab/cam/x/frame"
    )
    assert (
        remap_key("weaksight/cam/testing/frame", [("weaksight/cam/test", "x")])
        == "weaksight/cam/testing/frame"
    )
    net = MemoryNetwork()
    got = _collect(net, "**")
    opts = ReplayOptions(speed=0, select=[FRAMES], remap=[("weaksight/cam/test", "desk/cam/d0")], loop=2)
    stats = replay(MemoryBus(network=net), [recording], opts)
    assert [k for k, _, _ in got] == ["desk/cam/d0/frame"] * 6 and stats["desk/cam/d0/frame"]["messages"] == 6
    # status replies recorded from queryables are never replayed; everything else is, by default
    got.clear()
    replay(MemoryBus(network=net), [recording], ReplayOptions(speed=0))
    assert sorted({k for k, _, _ in got}) == [
        f"weaksight/cam/test/{s}" for s in ("frame", "proposals", "semantic")
    ]
    # a time window: the recording's messages are ~ms apart; a window of the first instant keeps a prefix
    info = read_info(recording)
    got.clear()
    replay(MemoryBus(network=net), [recording], ReplayOptions(speed=0, stop_s=0.0))
    first = [m for m in iter_messages(recording) if m.log_time == info.start_ns]
    assert len(got) == len([m for m in first if "status" not in m.topic]) >= 1


def test_replay_paces_at_the_recorded_speed(recording):
    msgs = [m for m in iter_messages(recording) if "status" not in m.topic]
    span = (msgs[-1].log_time - msgs[0].log_time) / 1e9
    net = MemoryNetwork()
    got = _collect(net, "**")
    t0 = time.monotonic()
    replay(MemoryBus(network=net), [recording], ReplayOptions(speed=0.5))
    assert len(got) == len(msgs)
    # every message waits for its due time: at half speed the replay lasts at least twice the recorded span
    assert got[-1][2] - t0 >= 2 * span * 0.99
    with pytest.raises(ValueError, match="speed"):
        ReplayOptions(speed=-1)


def test_replay_cli_refuses_bad_options_before_touching_the_bus(recording, tmp_path):
    import typer
    from typer.testing import CliRunner

    from weaksight.replay import register

    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)
    run = CliRunner().invoke
    res = run(app, ["replay", str(recording), "--remap", "nodelimiter"])
    assert res.exit_code == 2 and "FROM=TO" in " ".join(res.output.split())
    res = run(app, ["replay", str(tmp_path / "missing.mcap")])
    assert res.exit_code == 2 and "no such recording" in " ".join(res.output.split())
    res = run(app, ["replay", str(recording), "--speed", "-2"])
    assert res.exit_code == 2 and "speed" in res.output


def test_a_recording_cut_anywhere_reads_as_a_prefix(recording, tmp_path):
    full = [(m.topic, m.data) for m in iter_messages(recording)]
    data = recording.read_bytes()
    cut_file = tmp_path / "cut.mcap"
    for cut in np.linspace(16, len(data) - 1, 23).astype(int):  # inside headers, chunks, the summary
        cut_file.write_bytes(data[:cut])
        got = [(m.topic, m.data) for m in iter_messages(cut_file)]
        assert got == full[: len(got)]
    assert len(got) == len(full)  # cut in the summary section: every message is still there
    assert not read_info(cut_file).complete


def test_rotation_by_duration(tmp_path):
    net = MemoryNetwork()
    rec = Recorder(MemoryBus(network=net), tmp_path / "t.mcap", ["weaksight/**"], split_s=0.3, status_s=None)
    rec.start()
    pub = MemoryBus(network=net).publisher("weaksight/cam/c/frame", Frame, Delivery.LATEST)
    frame = scene_frame()
    stop = threading.Event()
    t = threading.Thread(target=rec.run, args=(stop,))
    t.start()
    try:
        pub.put(frame)
        wait_until(lambda: len(rec.files) >= 2, 30, what="a second file after 0.3 s")
        pub.put(frame.model_copy(update={"seq": 1}))
        wait_until(lambda: not rec.queue.items, 30, what="the queue drained")
    finally:
        stop.set()
        t.join()
    seqs = [m.decode().seq for p in rec.files for m in iter_messages(p)]
    assert seqs == [0, 1] and all(read_info(p).complete for p in rec.files)
