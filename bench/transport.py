"""`weaksight bench transport`: QHD RGB-D frames from one OS process to another over loopback.

For each transport (bare zenoh-python, weaksight raw, weaksight jpeg colour + png depth) and shared memory on
and off, a sender process and a receiver process connect over tcp/127.0.0.1 (scouting off) and run:

1. a throughput phase: the sender publishes as fast as the receiver allows (BLOCK congestion control, the
   RELIABLE stream semantics) for `seconds` or `frames`, whichever ends first; the receiver decodes every
   frame into numpy arrays. frames/s and MB/s are measured at the receiver.
2. a latency phase: `latency_frames` frames paced at `latency_rate_hz` (a camera's rate); latency is the time
   from just before encoding on the sender to the end of decoding on the receiver (one host, one clock).

The payload is a realistic image (a synthetic-world frame), not noise, so compression rates are honest.

Each side also reports its process CPU time per frame in the throughput phase (`tx_cpu_ms`, `rx_cpu_ms`,
all threads, zenoh's included). On a machine shared with other work the wall-clock figures mostly measure
the neighbours; CPU per frame does not, and `cpu_bound_fps` = 1000 / max(tx, rx) is what a core per process
would allow (an estimate, labelled as such).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.procs import free_port

QHD = (540, 960)  # height, width: the paper's Kinect v2 colour stream at half resolution
TRANSPORTS = ("zenoh", "weaksight-raw", "weaksight-jpeg+png")
KEY = "wsbench/cam/bench/frame"
END_SEQ = -1
# targets on a 2-core machine (issue 16; issue 2 asked 0.5x and 5 ms): raw frames/s as a share of bare
# zenoh's in the same run (shared memory on / off), raw median latency with shared memory, CPU per frame on
# each side at most this many times bare zenoh's
TARGET_RAW_SHARE_OF_ZENOH = {True: 0.8, False: 1.0}
TARGET_RAW_MEDIAN_MS = 3.0
TARGET_CPU_VS_ZENOH = 2.0
TARGET_COMPRESSED_FPS = 30.0


def make_payload_frame(path: Path, height: int, width: int) -> None:
    """One realistic RGB-D frame (the synthetic world, else the built-in table-top) saved for both processes."""
    from services.bridge.readers.synthetic import SyntheticReader, SynthOptions

    raw = next(SyntheticReader(SynthOptions(frames=1, width=width, height=height, seed=3)).frames(0, None, 1))
    k = raw.intrinsics
    np.savez(path, color=raw.color, depth=raw.depth, k=np.array([k.width, k.height, k.fx, k.fy, k.cx, k.cy]))


def _bus_config(listen: str | None, connect: str | None, shm: bool):
    from common.bus import BusConfig

    return BusConfig(
        listen=[listen] if listen else [],
        connect=[connect] if connect else [],
        multicast_scouting=False,
        shared_memory=shm,
    )


# --------------------------------------------------------------------------------------------------
# receiver
# --------------------------------------------------------------------------------------------------


def _receiver(transport: str, shm: bool, endpoint: str, ready: Callable[[], None], results: Callable) -> None:
    records: list[tuple[int, float, float, int]] = []  # (phase, stamp, decoded_at, bytes)
    cpu: list[float] = []  # process CPU time at the first throughput frame and at the first latency frame

    def mark(
        phase: int,
    ) -> None:  # process_time() is a costly syscall under load: twice per run, not per frame
        if (phase == 0 and not cpu) or (phase == 1 and len(cpu) == 1):
            cpu.append(time.process_time())

    sent_total = -1
    spilled = 0  # reliable samples our inbox had to park on disk (the consumer fell behind)
    cfg = _bus_config(endpoint, None, shm)
    try:
        if transport == "zenoh":
            import zenoh

            from common.bus import zenoh_config

            session = zenoh.open(zenoh_config(cfg))
            sub = session.declare_subscriber(KEY, zenoh.handlers.FifoChannel(16))
            ready()
            h, w = QHD
            while True:
                s = sub.recv()
                phase, seq, stamp = struct.unpack("<iqd", s.attachment.to_bytes())
                if seq == END_SEQ:
                    sent_total = phase
                    break
                data = s.payload.to_bytes()
                ncol = len(data) * 3 // 5  # (H, W, 3) uint8 then (H, W) uint16
                color = np.frombuffer(data, np.uint8, ncol).reshape(-1, w, 3)
                depth = np.frombuffer(data, np.uint16, offset=ncol).reshape(-1, w)
                assert color.shape[0] == depth.shape[0]
                records.append((phase, stamp, time.time(), len(data)))
                mark(phase)
            session.close()
        else:
            from common.bus import Delivery, ZenohBus
            from common.messages import Frame

            bus = ZenohBus(cfg)
            sub = bus.subscribe(KEY, Frame, Delivery.RELIABLE, depth=16)
            ready()
            while True:
                env = sub.recv_envelope(timeout=60)
                if env is None:
                    raise TimeoutError("receiver: no frame for 60 s")
                f = env.msg
                if f.video.startswith("end:"):
                    sent_total = int(f.video[4:])
                    break
                records.append((0 if f.video == "tp" else 1, f.stamp, time.time(), env.size))
                mark(records[-1][0])
            spilled = sub.stats.spilled
            bus.close()
        n_tp = sum(1 for r in records if r[0] == 0)
        cpu_ms = (cpu[1] - cpu[0]) / n_tp * 1000 if len(cpu) == 2 and n_tp else float("nan")
        results({"records": records, "sent": sent_total, "cpu_ms_per_frame": cpu_ms, "spilled": spilled})
    except Exception as e:  # report instead of hanging the parent
        results({"error": f"{type(e).__name__}: {e}"})


# --------------------------------------------------------------------------------------------------
# sender
# --------------------------------------------------------------------------------------------------


def _sender(
    transport: str,
    shm: bool,
    endpoint: str,
    payload: str,
    frames: int,
    seconds: float,
    lat_frames: int,
    lat_hz: float,
) -> dict[str, float]:
    z = np.load(payload)
    color, depth, k = z["color"], z["depth"], z["k"]
    cfg = _bus_config(None, endpoint, shm)
    if transport == "zenoh":
        import zenoh

        from common.bus import zenoh_config

        session = zenoh.open(zenoh_config(cfg))
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        while not pub.matching_status.matching:
            time.sleep(0.01)

        def send(phase: int, seq: int) -> None:
            att = struct.pack("<iqd", phase, seq, time.time())
            pub.put(color.tobytes() + depth.tobytes(), attachment=att)

        def end(total: int) -> None:
            pub.put(b"", attachment=struct.pack("<iqd", total, END_SEQ, time.time()))

        closer = session.close
    else:
        from common.bus import Delivery, ZenohBus
        from common.messages import CameraIntrinsics, Frame

        if transport.endswith("jpeg+png"):
            cfg = cfg.model_copy(update={"color_codec": "jpeg", "depth_codec": "png"})
        bus = ZenohBus(cfg)
        wpub = bus.publisher(KEY, Frame, Delivery.RELIABLE)
        while not wpub.matching():
            time.sleep(0.01)
        intr = CameraIntrinsics(
            width=int(k[0]), height=int(k[1]), fx=float(k[2]), fy=float(k[3]), cx=float(k[4]), cy=float(k[5])
        )
        frame = Frame(camera_id="bench", seq=0, intrinsics=intr, color=color, depth=depth, video="tp")

        def send(phase: int, seq: int) -> None:
            frame.seq, frame.video, frame.stamp = seq, "tp" if phase == 0 else "lat", time.time()
            wpub.put(frame)

        def end(total: int) -> None:
            tiny = Frame(
                camera_id="bench",
                seq=total,
                intrinsics=intr.model_copy(update={"width": 1, "height": 1, "cx": 0.5, "cy": 0.5}),
                video=f"end:{total}",
                color=np.zeros((1, 1, 3), np.uint8),
                depth=np.zeros((1, 1), np.uint16),
            )
            wpub.put(tiny)

        closer = bus.close
    seq = 0
    t0, c0 = time.monotonic(), time.process_time()
    while seq < frames and time.monotonic() - t0 < seconds:
        send(0, seq)
        seq += 1
    cpu_ms = (time.process_time() - c0) / max(1, seq) * 1000
    period = 1.0 / lat_hz
    next_t = time.monotonic() + 0.2  # let the throughput backlog drain first
    for _ in range(lat_frames):
        time.sleep(max(0.0, next_t - time.monotonic()))
        next_t += period
        send(1, seq)
        seq += 1
    end(seq)
    time.sleep(0.3)
    closer()
    return {"cpu_ms_per_frame": cpu_ms}


def _child_main(argv: list[str]) -> None:
    """`python -m bench.transport rx|tx ...`: one side of a run, in a fresh interpreter (no re-import of
    the parent's __main__, which for the `weaksight` script would load every service)."""
    role, transport, shm, endpoint = argv[0], argv[1], argv[2] == "1", argv[3]
    if role == "rx":
        _receiver(
            transport,
            shm,
            endpoint,
            lambda: print("READY", flush=True),
            lambda d: print(json.dumps(d), flush=True),
        )
    else:
        payload, frames, seconds, lat_frames, lat_hz = (
            argv[4],
            int(argv[5]),
            float(argv[6]),
            int(argv[7]),
            float(argv[8]),
        )
        print(
            json.dumps(_sender(transport, shm, endpoint, payload, frames, seconds, lat_frames, lat_hz)),
            flush=True,
        )


# --------------------------------------------------------------------------------------------------
# one run and the whole bench
# --------------------------------------------------------------------------------------------------


def _percentile(x: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if x else float("nan")


def run_one(
    transport: str, shm: bool, payload: Path, frames: int, seconds: float, lat_frames: int, lat_hz: float
) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    base = [sys.executable, "-m", "bench.transport"]
    flag = "1" if shm else "0"
    rx = subprocess.Popen(
        [*base, "rx", transport, flag, endpoint], stdout=subprocess.PIPE, text=True, env=env
    )
    tx = None
    timeout = 60 + seconds + lat_frames / lat_hz
    try:
        if rx.stdout.readline().strip() != "READY":
            raise RuntimeError(f"{transport}: the receiver did not start")
        args = [str(payload), str(frames), str(seconds), str(lat_frames), str(lat_hz)]
        tx = subprocess.Popen(
            [*base, "tx", transport, flag, endpoint, *args], stdout=subprocess.PIPE, text=True, env=env
        )
        out_rx, _ = rx.communicate(timeout=timeout)
        out_tx, _ = tx.communicate(timeout=30)
        res = json.loads(out_rx.strip().splitlines()[-1])
        res["tx_cpu_ms_per_frame"] = json.loads(out_tx.strip().splitlines()[-1])["cpu_ms_per_frame"]
    except (subprocess.TimeoutExpired, RuntimeError, ValueError, IndexError) as e:
        res = {"error": f"{type(e).__name__}: {e}"}
    finally:
        for p in (tx, rx):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
    row: dict[str, Any] = {"transport": transport, "shm": shm}
    if "error" in res:
        row["error"] = res["error"]
        return row
    rec = res["records"]
    tp = [r for r in rec if r[0] == 0]
    lat = [(r[2] - r[1]) * 1000 for r in rec if r[0] == 1]
    span = tp[-1][2] - tp[0][2] if len(tp) > 1 else float("nan")
    fps = (len(tp) - 1) / span if len(tp) > 1 and span > 0 else float("nan")
    size = float(np.mean([r[3] for r in tp])) if tp else float("nan")
    row.update(
        frames=len(tp),
        fps=round(fps, 1),
        MB_s=round(fps * size / 1e6, 1),
        payload_MB=round(size / 1e6, 3),
        lat_median_ms=round(_percentile(lat, 50), 2),
        lat_p99_ms=round(_percentile(lat, 99), 2),
        saturated_lat_median_ms=round(_percentile([(r[2] - r[1]) * 1000 for r in tp], 50), 2),
        lost=res["sent"] - len(rec),
        spilled=res.get("spilled", 0),
        tx_cpu_ms=round(res["tx_cpu_ms_per_frame"], 2),
        rx_cpu_ms=round(res["cpu_ms_per_frame"], 2),
        # what frames/s would be with a core per process: robust to a busy machine, an estimate not a measurement
        cpu_bound_fps=round(1000.0 / max(res["tx_cpu_ms_per_frame"], res["cpu_ms_per_frame"]), 1),
    )
    return row


def run_transport_bench(
    frames: int = 2000,
    seconds: float = 3.0,
    shm: tuple[bool, ...] = (True, False),
    transports: tuple[str, ...] = TRANSPORTS,
    latency_frames: int = 90,
    latency_rate_hz: float = 30.0,
    repeats: int = 1,
    height: int = QHD[0],
    width: int = QHD[1],
    progress: bool = True,
    quick: bool = False,
) -> dict[str, Any]:
    """Figures for every (transport, shm) pair plus the issue's targets, as a dict (`rows`, `targets`).

    With `repeats` > 1 the configurations run interleaved that many times and each row is the run with the
    highest frames/s (on a shared machine the best run is the least disturbed one); `runs_fps` lists all."""
    if quick:  # a smoke run: every configuration, briefly; not the target figures
        frames, seconds, latency_frames = min(frames, 300), min(seconds, 0.7), min(latency_frames, 20)
    if repeats < 1:
        raise ValueError(f"repeats: must be >= 1, got {repeats}")
    for t in transports:
        if t not in TRANSPORTS:
            raise ValueError(f"transports: {t!r} is not one of {', '.join(TRANSPORTS)}")
    from rich.progress import Progress

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        payload = Path(tmp) / "frame.npz"
        make_payload_frame(payload, height, width)
        jobs = [(t, s) for s in shm for t in transports]
        runs: dict[tuple[str, bool], list[dict[str, Any]]] = {j: [] for j in jobs}
        with Progress(disable=not progress, transient=True) as prog:
            task = prog.add_task("transport bench", total=len(jobs) * repeats)
            for _ in range(repeats):
                for t, s in jobs:
                    prog.update(task, description=f"{t} shm={'on' if s else 'off'}")
                    runs[(t, s)].append(
                        run_one(t, s, payload, frames, seconds, latency_frames, latency_rate_hz)
                    )
                    prog.advance(task)
        for j in jobs:
            ok = [r for r in runs[j] if "error" not in r]
            best = max(ok, key=lambda r: r["fps"]) if ok else runs[j][0]
            rows.append({**best, "runs_fps": [r.get("fps") for r in runs[j]]} if repeats > 1 else best)
    return {
        "rows": rows,
        "targets": check_targets(rows),
        "settings": dict(
            frames=frames,
            seconds=seconds,
            shm=list(shm),
            latency_frames=latency_frames,
            repeats=repeats,
            quick=quick,
            latency_rate_hz=latency_rate_hz,
            height=height,
            width=width,
            payload="synthetic-world frame",
        ),
    }


def check_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets per shm setting: raw frames/s >= 0.8x (SHM on) / 1.0x (off) bare zenoh's, raw
    median < 3 ms with SHM, CPU per frame on each side <= 2x bare zenoh's, jpeg >= 30/s."""
    out = []
    by = {(r["transport"], r["shm"]): r for r in rows if "error" not in r}
    for s in sorted({r["shm"] for r in rows}, reverse=True):
        z, raw, comp = by.get(("zenoh", s)), by.get(("weaksight-raw", s)), by.get(("weaksight-jpeg+png", s))
        if z and raw:
            share = raw["fps"] / z["fps"] if z["fps"] else float("nan")
            want = TARGET_RAW_SHARE_OF_ZENOH[s]
            out.append(
                dict(shm=s, target=f"raw fps >= {want} x zenoh", value=round(share, 2), ok=share >= want)
            )
            for side in ("tx", "rx"):
                ratio = raw[f"{side}_cpu_ms"] / z[f"{side}_cpu_ms"] if z[f"{side}_cpu_ms"] else float("nan")
                out.append(
                    dict(
                        shm=s,
                        target=f"raw {side} CPU/frame <= {TARGET_CPU_VS_ZENOH} x zenoh",
                        value=round(ratio, 2),
                        ok=ratio <= TARGET_CPU_VS_ZENOH,
                    )
                )
        if raw and s:
            out.append(
                dict(
                    shm=s,
                    target=f"raw median latency < {TARGET_RAW_MEDIAN_MS:g} ms",
                    value=raw["lat_median_ms"],
                    ok=raw["lat_median_ms"] < TARGET_RAW_MEDIAN_MS,
                )
            )
        if comp:
            out.append(
                dict(
                    shm=s,
                    target="jpeg+png fps >= 30",
                    value=comp["fps"],
                    ok=comp["fps"] >= TARGET_COMPRESSED_FPS,
                )
            )
    return out


if __name__ == "__main__":
    _child_main(sys.argv[1:])
