"""`weaksight bench pipeline`: the live pipeline's real ceiling, every stage in its own OS process.

A router, one segmenter, one recognizer and one bridge per camera run as separate processes (the way a user
runs them); each bridge publishes a preloaded synthetic video (frames decoded in memory, so disk and PNG are
not the limit) as fast as it can, looping. The bench subscribes to the semantic stream and reports, per
number of cameras: semantic results/s, end-to-end latency (bridge publish -> result received; one host, one
clock), frames published / segmented / recognised, per stage what its one-deep keep-newest inbox overwrote
(`*_dropped`) and which sequence numbers never arrived (`*_gaps`: on a keep-newest stream Zenoh's DROP
congestion control at the sender, the same rule before the wire; on the reliable segmenter -> recognizer
stream there must be none), the CPU each process used (% of a core, and ms per semantic result: the figure
that survives a machine shared with other work), and the load average. The unpaced bridges run at a lower
priority (`bridge_nice`), so the load generator does not take the CPU of the stages it measures.

`weaksight bench live-first`: one camera paced like the demo's live replay (10 fps) beside a labeler's
feature recompute (`_FeatureLoad`: 64-crop feature requests to the recognizer, back to back), with the
recognizer's live-first rules (services/recognizer/priority.py, node.py's feature thread) off and on, and
without the load.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.procs import free_port, stop_all
from common.bus import BusConfig, Delivery, ZenohBus
from common.messages import SemanticResult, ServiceStatus
from common.protocols.features import FeatureClient

WARMUP_TIMEOUT_S = 180.0  # first results need model loading and numba compilation in fresh processes
SETTLE_S = 3.0  # after the first result, before the measured window: every camera up to speed
# An unpaced bridge is a busy loop (encode + send a 2.6 MB frame, again and again): at the same priority it
# takes a third of a 2-core machine from the stages it feeds (measured: ~34 ms of CPU per semantic result).
# A camera does not; so the bridges run at a lower priority and publish with whatever CPU the stages leave.
BRIDGE_NICE = 10


def _dataset(root: Path, frames: int, objects: int, seed: int) -> Path:
    from synth import generate_video

    out = root / f"pipeline-{frames}f-{objects}o-s{seed}"
    if not (out / "manifest.json").exists():
        generate_video(out, split="test", num_objects=objects, num_frames=frames, seed=seed)
    return out


class _Collector:
    """Semantic results from every camera, received in its own thread (never inside zenoh's)."""

    def __init__(self, bus: ZenohBus):
        self.sub = bus.subscribe(bus.keys.semantic("*"), SemanticResult, Delivery.LATEST, depth=64)
        self.rows: list[tuple[float, str, float]] = []  # (received, camera, latency s)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.sub.recv(timeout=0.2)
            if msg is not None:
                now = time.time()
                self.rows.append(
                    (now, msg.camera_id, now - msg.frame_stamp if msg.frame_stamp else float("nan"))
                )

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)


class _FeatureLoad:
    """A labeler recomputing its store's features after a deploy: `crops`-crop FeatureRequests of `side`-px
    crops (the segmenter's) to the recognizer, one after another, in its own thread."""

    def __init__(self, bus: ZenohBus, instance: str, crops: int = 64, side: int = 224, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.rgb = rng.integers(0, 256, (crops, side, side, 3), dtype=np.uint8)
        self.depth = rng.integers(500, 1500, (crops, side, side), dtype=np.uint16)
        self.client = FeatureClient(bus, instance, timeout=60.0)
        self.answered: list[tuple[float, int]] = []  # (time, crops)
        self.errors = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                feats, _, _ = self.client(self.rgb, self.depth, 0.001)
            except Exception:  # counted; the load goes on, as a labeler's retry does
                self.errors += 1
                self.stop.wait(0.5)
                continue
            self.answered.append((time.time(), len(feats)))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=65)


def _statuses(bus: ZenohBus) -> dict[str, ServiceStatus]:
    out: dict[str, ServiceStatus] = {}
    for _key, data, err in bus.request_raw(bus.keys.status(), None, 3.0):
        if data and not err:
            st = bus.codec.decode(data, ServiceStatus)
            out[st.instance] = st
    return out


def _renice(pid: int, by: int) -> None:
    import psutil

    try:
        proc = psutil.Process(pid)
        proc.nice(min(19, proc.nice() + by))
    except psutil.Error:
        pass


def _cpu_s(pid: int) -> float:
    import psutil

    try:
        t = psutil.Process(pid).cpu_times()
        return t.user + t.system
    except psutil.Error:
        return float("nan")


def run_one(
    cameras: int,
    video: Path,
    seconds: float,
    arch: str,
    device: str,
    rate_hz: float = 0.0,
    bridge_nice: int = BRIDGE_NICE,
    feature_load: bool = False,
    recognizer_set: tuple[str, ...] = (),
) -> dict[str, Any]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    py = [sys.executable, "-m", "weaksight.cli"]
    bus_flags = ["--connect", endpoint, "--no-multicast", "--mode", "peer", "--listen", "tcp/127.0.0.1:0"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    procs: dict[str, subprocess.Popen] = {}
    log_dir = Path(tempfile.mkdtemp(prefix="ws-bench-pipeline-"))

    def start(name: str, args: list[str]) -> None:
        log = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process below
        procs[name] = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT)

    start("router", [*py, "router", "--listen", endpoint, "--no-multicast"])
    time.sleep(0.5)  # the router's listen socket first, so no peer waits on its reconnect back-off
    # no labeler in this bench: no outbox (it would keep every set for a labeler that never comes)
    start(
        "segmenter",
        [*py, "segmenter", "run", *bus_flags, "--instance", "bench-segmenter", "--set", "outbox="],
    )
    start(
        "recognizer",
        [*py, "recognizer", "run", *bus_flags, "--instance", "bench-recognizer"]
        + ["--set", f"net.arch={arch}", "--set", f"net.device={device}", "--set", "net.cloud=true"]
        + [a for kv in recognizer_set for a in ("--set", kv)],
    )
    bus = ZenohBus(BusConfig(connect=[endpoint], multicast_scouting=False, listen=["tcp/127.0.0.1:0"]))
    collector = _Collector(bus)
    load: _FeatureLoad | None = None
    try:
        deadline = time.monotonic() + WARMUP_TIMEOUT_S
        while len({k.split("/")[-2] for k in bus.alive(bus.keys.alive())} & {"segmenter", "recognizer"}) < 2:
            if time.monotonic() > deadline:
                raise TimeoutError(f"segmenter and recognizer not alive after {WARMUP_TIMEOUT_S:.0f} s")
            time.sleep(0.2)
        for c in range(cameras):
            start(
                f"bridge-cam{c}",
                [*py, "bridge", "run", *bus_flags, "--instance", f"bench-bridge-cam{c}"]
                + [
                    "--set",
                    f"source=folder:{video}",
                    "--set",
                    f"camera_id=cam{c}",
                    "--set",
                    f"rate_hz={rate_hz}",
                ]
                + ["--set", "loop=true", "--set", "preload=true", "--set", "delivery=latest"],
            )
        while not collector.rows:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no semantic result within {WARMUP_TIMEOUT_S:.0f} s (logs in {log_dir})")
            time.sleep(0.1)
        # lowered only once they publish: a bridge that preloads at the lowest priority on a busy machine
        # may not start within the warm-up time at all
        for name, p in procs.items():
            if name.startswith("bridge") and bridge_nice:
                _renice(p.pid, bridge_nice)
        if feature_load:
            load = _FeatureLoad(bus, "bench-recognizer")
        time.sleep(SETTLE_S)
        before = _statuses(bus)
        cpu0 = {n: _cpu_s(p.pid) for n, p in procs.items()}
        t0 = time.time()
        time.sleep(seconds)
        t1 = time.time()
        cpu1 = {n: _cpu_s(p.pid) for n, p in procs.items()}
        after = _statuses(bus)
    finally:
        if load is not None:
            load.close()
        collector.close()
        bus.close()
        stop_all(procs.values(), grace_s=10.0)
    window = [r for r in collector.rows if t0 <= r[0] < t1]
    lat = np.array([r[2] for r in window if np.isfinite(r[2])]) * 1e3

    def delta(instance: str, field: str, counter: str | None = None) -> float:
        a, b = after.get(instance), before.get(instance)
        if a is None or b is None:
            return float("nan")
        va = a.counters.get(counter, 0.0) if counter else getattr(a, field)
        vb = b.counters.get(counter, 0.0) if counter else getattr(b, field)
        return va - vb

    def stream(instance: str, suffix: str, what: str) -> float:
        # an input's own counters (common/service.py): in.<key>.dropped / .lost / .received
        a, b = after.get(instance), before.get(instance)
        if a is None or b is None:
            return float("nan")
        tail = f"{suffix}.{what}"
        return sum(v - b.counters.get(k, 0.0) for k, v in a.counters.items() if k.endswith(tail))

    published = sum(delta(f"bench-bridge-cam{c}", "", "frames") for c in range(cameras))
    segmented = delta("bench-segmenter", "", "frames")
    recognised = delta("bench-recognizer", "", "frames")
    n = len(window)
    return {
        "cameras": cameras,
        "results_per_s": round(n / (t1 - t0), 2),
        "latency_median_ms": round(float(np.median(lat)), 1) if lat.size else None,
        "latency_p90_ms": round(float(np.percentile(lat, 90)), 1) if lat.size else None,
        "published": published,
        "segmented": segmented,
        "recognised": recognised,
        "results": n,
        # per stage: `dropped` = overwritten in the one-deep keep-newest inbox (the documented rule);
        # `gaps` = sequence numbers that never arrived: on a keep-newest stream, Zenoh's DROP congestion
        # control at the sender (the same rule, applied before the wire); anything else would be a loss
        "segmenter_dropped": stream("bench-segmenter", "/frame", "dropped"),
        "segmenter_gaps": stream("bench-segmenter", "/frame", "lost"),
        "recognizer_dropped": stream("bench-recognizer", "/proposals", "dropped"),
        "recognizer_gaps": stream("bench-recognizer", "/proposals", "lost"),
        "sink_dropped": collector.sub.stats.dropped,
        "sink_gaps": collector.sub.stats.lost,
        "segmenter_skipped": delta("bench-segmenter", "skipped"),
        "recognizer_skipped": delta("bench-recognizer", "skipped"),
        "errors": sum(delta(i, "errors") for i in after),
        "cpu_percent": {k: round(100 * (cpu1[k] - cpu0[k]) / (t1 - t0), 1) for k in procs},
        # CPU per semantic result: what each stage costs, less sensitive to other work on the machine
        "cpu_ms_per_result": {k: round(1e3 * (cpu1[k] - cpu0[k]) / n, 1) if n else None for k in procs},
        "window_s": round(t1 - t0, 2),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
        "feature_crops_per_s": (
            round(sum(k for t, k in load.answered if t0 <= t < t1) / (t1 - t0), 1) if load else None
        ),
        "feature_errors": load.errors if load else None,
        "feature_batches_waited": delta("bench-recognizer", "", "feature_batches_waited"),
    }


def _table_row(r: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    """One run_one result as a flat table row: `keys`, then each process's CPU and the load average."""
    return (
        {k: r[k] for k in keys}
        | {f"cpu_{k}": v for k, v in r["cpu_percent"].items()}
        | {f"cpu_ms_per_result_{k}": v for k, v in r["cpu_ms_per_result"].items()}
        | {"load_avg_1m": r["load_avg"][0]}
    )


def run_pipeline_bench(
    cameras: tuple[int, ...] = (1, 2, 4),
    seconds: float = 20.0,
    frames: int = 24,
    objects: int = 6,
    arch: str = "lite",
    device: str = "cpu",
    seed: int = 0,
    rate_hz: float = 0.0,
    quick: bool = False,
    data_dir: str | Path | None = None,
    bridge_nice: int = BRIDGE_NICE,
) -> dict[str, Any]:
    """rate_hz: each bridge's publish rate (0: as fast as it can); bridge_nice: how much lower the
    bridges' priority is (0: the same as the stages'). quick=True (CI): one camera, a 4-frame video, a 3 s
    window: it runs, no figure is meant."""
    if quick:
        cameras, seconds, frames = (1,), 3.0, 4
    root = Path(data_dir) if data_dir else Path(tempfile.gettempdir()) / "weaksight-bench-data"
    video = _dataset(root, frames, objects, seed)
    rows = []
    for n in cameras:
        try:
            rows.append(run_one(n, video, seconds, arch, device, rate_hz, bridge_nice))
        except TimeoutError as e:  # one camera count that never started does not hide the others
            if quick:
                raise
            rows.append({"cameras": n, "error": str(e)})
    keys = ("cameras", "results_per_s", "latency_median_ms", "latency_p90_ms", "published", "segmented",
            "recognised", "results", "segmenter_dropped", "segmenter_gaps", "recognizer_dropped",
            "recognizer_gaps", "sink_dropped", "sink_gaps", "errors")  # fmt: skip
    table = [_table_row(r, keys) if "error" not in r else r for r in rows]
    return {
        "rows": table,
        "settings": {
            "frame": "540x960 synthetic, preloaded, keep-newest",
            "bridge_rate_hz": rate_hz or "unpaced",
            "bridge_nice": bridge_nice,
            "objects": objects,
            "video_frames": frames,
            "arch": arch,
            "device": device,
            "window_s": seconds,
        },
    }


def run_live_first_bench(
    seconds: float = 30.0,
    rate_hz: float = 10.0,
    frames: int = 24,
    objects: int = 6,
    seed: int = 0,
    quick: bool = False,
    data_dir: str | Path | None = None,
) -> dict[str, Any]:
    """One camera at `rate_hz` (the demo's live replay: 10 fps) with the lite nets: without a feature load,
    then beside a labeler's recompute with the recognizer's live-first rules off (feature_yield_s = 0,
    feature_nice = 0), on (its defaults: batches wait for a frame in progress, the feature thread at a lower
    priority) and on with the pause rule (feature_quiet_s = 0.25). quick=True (CI): the defaults only, a 3 s
    window on a 4-frame video, no figure meant."""
    if quick:
        seconds, frames = 3.0, 4
    root = Path(data_dir) if data_dir else Path(tempfile.gettempdir()) / "weaksight-bench-data"
    video = _dataset(root, frames, objects, seed)
    off = ("feature_yield_s=0", "feature_nice=0")
    runs = (("no feature load", False, ()), ("load, live-first off", True, off),
            ("load, live-first on", True, ()), ("load, on + pause rule", True, ("feature_quiet_s=0.25",)))  # fmt: skip
    if quick:  # one start of the processes, not four (CI)
        runs = runs[2:3]
    keys = ("results_per_s", "latency_median_ms", "latency_p90_ms", "published", "results", "recognizer_dropped",
            "feature_crops_per_s", "feature_errors", "feature_batches_waited", "errors")  # fmt: skip
    rows = []
    for name, load, sets in runs:
        r = run_one(1, video, seconds, "lite", "cpu", rate_hz, 0, feature_load=load, recognizer_set=sets)
        rows.append({"run": name} | _table_row(r, keys))
    return {"rows": rows, "settings": {"rate_hz": rate_hz, "window_s": seconds, "video_frames": frames}}
