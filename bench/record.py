"""`weaksight bench record`: can the recorder keep up with one 540x960 camera at 10 fps, raw frames?

Two OS processes on loopback Zenoh: a publisher that sends raw (uncompressed) RGB-D frames as the bridge
does (keep-latest delivery, DROP congestion control) at a fixed rate, and the recorder writing MCAP. The
recorder process reports its own CPU time (every thread: Zenoh's receive threads, the writer, the status
poller) over the time it recorded, its drops (queue full: samples the recorder itself lost) and the
upstream losses it saw (sequence gaps). One run per chunk compression.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.procs import free_port

ROOT = Path(__file__).resolve().parent.parent
FPS = 10.0  # the target's camera rate
WIDTH, HEIGHT = 960, 540
CPU_TARGET_PCT = 15.0


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _bus(listen: str | None = None, connect: str | None = None) -> Any:
    from common.bus import BusConfig, ZenohBus

    return ZenohBus(
        BusConfig(
            listen=[listen] if listen else [], connect=[connect] if connect else [], multicast_scouting=False
        )
    )


def publisher_main(endpoint: str, n: int, fps: float) -> None:
    from common.bus import Delivery
    from common.messages import Frame
    from synth.testscenes import render, tabletop_scene

    frame, _ = render(tabletop_scene(5, seed=2), width=WIDTH, height=HEIGHT, noise_m=0.001)
    bus = _bus(connect=endpoint)
    pub = bus.publisher(bus.keys.frame("bench"), Frame, Delivery.LATEST)
    deadline = time.monotonic() + 30
    while not pub.matching() and time.monotonic() < deadline:  # type: ignore[attr-defined]
        time.sleep(0.05)
    t0 = time.monotonic()
    for i in range(n):
        due = t0 + i / fps
        while (left := due - time.monotonic()) > 0:
            time.sleep(left)
        pub.put(frame.model_copy(update={"seq": i, "stamp": time.time()}))
    time.sleep(0.5)
    bus.close()


def recorder_main(endpoint: str, out: str, n: int, compression: str, timeout_s: float) -> None:
    import threading

    from common.recorder import Recorder

    bus = _bus(listen=endpoint)
    rec = Recorder(bus, out, [bus.keys.frame("*")], compression=compression)
    rec.start()
    print("READY", flush=True)
    first: dict[str, float] = {}
    last: dict[str, float] = {}

    stop = threading.Event()

    def watch() -> None:
        """The clock runs from the first frame written to the last one; stop after n, or 3 s without a frame
        (frames lost upstream never come), or the timeout."""
        seen = 0
        while not stop.wait(0.005):
            try:
                got = sum(s.messages for s in (rec._file.stats.values() if rec._file else []))
            except RuntimeError:  # the writer added a channel while we looked
                continue
            now = time.monotonic()
            if got and "t" not in first:
                first["t"], first["cpu"] = now, _cpu_s()
            if got > seen:
                seen = got
                last["t"], last["cpu"] = now, _cpu_s()
            if got >= n or (seen and now - last["t"] > 3.0):
                break
        stop.set()

    threading.Thread(target=watch, daemon=True).start()
    threading.Timer(timeout_s, stop.set).start()
    rec.run(stop)
    bus.close()
    tot = rec.totals()
    wall = last.get("t", 0.0) - first.get("t", 0.0)
    cpu = last.get("cpu", 0.0) - first.get("cpu", 0.0)
    size = sum(os.path.getsize(p) for p in rec.files)
    key = next(iter(tot), "")
    v = tot.get(key, {})
    print(
        "RESULT "
        + json.dumps(
            {
                "compression": compression,
                "frames_recorded": v.get("messages", 0),
                "drops_recorder": v.get("drops", 0),
                "lost_upstream": v.get("lost", 0),
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "cpu_pct_of_core": round(100 * cpu / wall, 1) if wall > 0 else None,
                "file_MB": round(size / 1e6, 1),
                "payload_MB_s": round(v.get("bytes", 0) / 1e6 / wall, 1) if wall > 0 else None,
                "queue_high_water_MB": round(rec.queue.high_water / 1e6, 1),
            }
        ),
        flush=True,
    )


def _one(compression: str, n: int, tmp: Path) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    out = tmp / f"bench_{compression}.mcap"
    timeout = n / FPS + 60
    rec = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.record",
            "recorder",
            endpoint,
            str(out),
            str(n),
            compression,
            str(timeout),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
    )
    assert rec.stdout is not None
    line = rec.stdout.readline()
    if not line.startswith("READY"):
        rec.kill()
        raise RuntimeError(f"recorder did not start: {line!r}")
    pub = subprocess.Popen(
        [sys.executable, "-m", "bench.record", "publisher", endpoint, str(n), str(FPS)], env=env, cwd=ROOT
    )
    try:
        pub.wait(timeout=timeout)
        res = None
        for line in rec.stdout:
            if line.startswith("RESULT "):
                res = json.loads(line[7:])
        rec.wait(timeout=60)
    finally:
        for p in (pub, rec):
            if p.poll() is None:
                p.kill()
    if res is None:
        raise RuntimeError("recorder gave no result")
    res["frames_published"] = n
    res["file_readable"] = _readable(out)
    out.unlink(missing_ok=True)
    return res


def _readable(path: Path) -> bool:
    """The file passes the mcap library's own reader: summary present, every message's chunk CRC checked."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        r = make_reader(f, validate_crcs=True)
        n = sum(1 for _ in r.iter_messages())
        s = r.get_summary()
    return s is not None and n == sum(s.statistics.channel_message_counts.values())


def run_record_bench(quick: bool = False) -> dict[str, Any]:
    n = int(FPS * (3 if quick else 30))
    comps = ["lz4"] if quick else ["none", "lz4", "zstd"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="weaksight-bench-record-") as d:
        for c in comps:
            rows.append(_one(c, n, Path(d)))
    return {
        "rows": rows,
        "camera": f"{HEIGHT}x{WIDTH} RGB + 16-bit depth, raw codec, {FPS:g} fps",
        "cpu_target_pct_of_core": CPU_TARGET_PCT,
        "cores": os.cpu_count(),
    }


if __name__ == "__main__":
    role = sys.argv[1]
    if role == "publisher":
        publisher_main(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]))
    elif role == "recorder":
        recorder_main(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5], float(sys.argv[6]))
    else:
        raise SystemExit(f"unknown role {role!r}")
