"""`weaksight bench chaos`: malformed payloads on every input key of the running services.

The segmenter, the recognizer and the labeler run as their own processes (``weaksight <service> run``), in
peer mode connected to this process's Zenoh session, which runs as the router on a loopback port. For each
input key (the streams they subscribe to and the requests with a body they serve) the bench sends
``per_key`` payloads that this side's own codec refuses, cycling through six kinds: random bytes, truncated
msgpack, wrong types, out-of-bounds fields, huge claimed sizes, NaN/inf. Then, per service and key, it
checks:

* the process is alive;
* every payload is counted: ``rejected`` (the status' ``in.<key>.rejected``), plus, on a keep-newest stream,
  ``dropped`` (overwritten in the one-deep inbox before it was decoded), on a newest-per-publisher stream
  (model announcements) ``coalesced`` (replaced by the same sender's next payload before it was decoded);
* its resident memory grew by less than 100 MB;
* a valid message sent after the flood is processed within 1 s (a frame comes out as a ProposalSet, a
  ProposalSet as a SemanticResult and as stored proposals, an announcement is received, a request answered).
"""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from bench.procs import free_port, spawn, stop_all
from common.bus import BusConfig, ZenohBus
from common.codec import Codec, CodecError
from common.messages import (
    FeatureRequest,
    Frame,
    JobClaim,
    LabelEvent,
    Message,
    ModelAnnouncement,
    ServiceStatus,
)

CAMERA = "chaos"
KINDS = ("random_bytes", "truncated", "wrong_type", "out_of_bounds", "huge_size", "nan")
START_TIMEOUT_S = 120.0
VALID_WITHIN_S = 1.0  # the target: a valid message after the flood is processed this fast
VALID_WAIT_S = 15.0  # how long the check waits, so a slow (loaded) machine still gets a figure
RSS_LIMIT_MB = 100.0
RAW = Codec()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


# --- valid templates (small enough that every array travels inline in the msgpack header) --------------


def _templates() -> dict[str, Message]:
    from common.messages import CameraIntrinsics
    from synth.proposals import make_proposal, make_set

    k = CameraIntrinsics(width=16, height=16, fx=12.0, fy=12.0, cx=8.0, cy=8.0)
    frame = Frame(
        camera_id=CAMERA, seq=0, intrinsics=k, color=np.zeros((16, 16, 3), np.uint8),
        depth=np.full((16, 16), 800, np.uint16),
    )  # fmt: skip
    pset = make_set([make_proposal(0, (2, 2, 10, 10), image_size=(16, 16), crop=16)], image_size=(16, 16))
    pset = pset.model_copy(update={"camera_id": CAMERA})
    return {
        "Frame": frame,
        "ProposalSet": pset,
        "ModelAnnouncement": ModelAnnouncement(
            version="chaos", action="registered", arch="lite", classes=["a"]
        ),
        "FeatureRequest": FeatureRequest(
            rgb_crops=np.zeros((1, 16, 16, 3), np.uint8), depth_crops=np.zeros((1, 16, 16), np.uint16)
        ),
        "LabelEvent": LabelEvent(proposal_ids=["chaos/x/0/0"], label="cans"),
        "JobClaim": JobClaim(trainer="chaos"),
    }


OUT_OF_BOUNDS: dict[str, list[tuple[tuple, Any]]] = {
    "Frame": [
        (("seq",), -1),
        (("depth_scale",), 0.0),
        (("intrinsics", "width"), 2**31),
        (("intrinsics", "height"), -1),
    ],
    "ProposalSet": [
        (("image_size",), [2**31, -1]),
        (("image_size",), [16000, 16000]),
        (("depth_scale",), -1.0),
        (("proposals", 0, "box"), [0, 0, 99999, 5]),
        (("proposals", 0, "num_points"), -5),
        (("proposals", 0, "extent"), [1e9, 0, 0]),
        (("proposals", 0, "mask", "size"), [0, 0]),
    ],  # fmt: skip
    "ModelAnnouncement": [(("size_bytes",), -1), (("sha256",), "zz"), (("classes",), ["a"] * 5000)],
    "FeatureRequest": [(("depth_scale",), 0.0), (("proposal_ids",), ["a"] * 3)],
    "LabelEvent": [(("confidence",), 2.0), (("proposal_ids",), ["x" * 10_000])],
    "JobClaim": [(("lease_s",), -1.0), (("trainer",), "")],
}
WRONG = ["x", [], {}, 1.5e308, None, b"\x00", [1, "a"], {"$nd": "raw"}]


def _set(body: Any, path: tuple, value: Any) -> bool:
    d = body
    for p in path[:-1]:
        if isinstance(d, dict) and p in d or isinstance(d, list) and isinstance(p, int) and p < len(d):
            d = d[p]
        else:
            return False
    d[path[-1]] = value
    return True


def _floats(obj: Any, out: list) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, float):
                out.append((obj, k))
            else:
                _floats(v, out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            if isinstance(v, float):
                out.append((obj, i))
            else:
                _floats(v, out)


def _arrays(obj: Any, out: list) -> None:
    if isinstance(obj, dict):
        if "$nd" in obj:
            out.append(obj)
        for v in obj.values():
            _arrays(v, out)
    elif isinstance(obj, list):
        for v in obj:
            _arrays(v, out)


def _malformed(kind: str, msg: Message, rng: random.Random) -> bytes:
    """One payload of `kind` derived from the valid `msg` (it may still be valid: the caller checks)."""
    good = RAW.encode(msg)
    body = msgpack.unpackb(good, raw=False)
    if kind == "random_bytes":
        return rng.randbytes(rng.randint(1, 512))
    if kind == "truncated":
        return good[: rng.randint(1, len(good) - 1)]
    if kind == "wrong_type":
        field = rng.choice([k for k in body if k not in ("kind", "schema_version")])
        body[field] = rng.choice(WRONG)
    elif kind == "out_of_bounds":
        path, value = rng.choice(OUT_OF_BOUNDS[msg.kind])
        _set(body, path, value)
    elif kind == "huge_size":
        arrays: list = []
        _arrays(body, arrays)
        if arrays and rng.random() < 0.7:
            rng.choice(arrays)["shape"] = [16000, 16000, 3][: rng.randint(1, 3)] + [16000]
        else:  # a msgpack bin header claiming 500 MB, followed by a few bytes
            return good[:8] + b"\xc6" + (500_000_000).to_bytes(4, "big") + rng.randbytes(16)
    elif kind == "nan":
        floats: list = []
        _floats(body, floats)
        if not floats:
            body[rng.choice([k for k in body if k != "kind"])] = math.nan
        for obj, k in rng.sample(floats, max(1, len(floats) // 2)) if floats else []:
            obj[k] = rng.choice([math.nan, math.inf, -math.inf])
    return msgpack.packb(body, use_bin_type=True)


def payloads(msg: Message, n: int, seed: int = 0) -> tuple[list[bytes], dict[str, int]]:
    """`n` payloads our own codec refuses, as evenly over KINDS as they come; returns them and the counts."""
    rng = random.Random(seed)
    out: list[bytes] = []
    counts = dict.fromkeys(KINDS, 0)
    i = 0
    while len(out) < n:
        kind = KINDS[i % len(KINDS)]
        i += 1
        data = _malformed(kind, msg, rng)
        try:
            RAW.decode(data, type(msg))
        except CodecError:
            out.append(data)
            counts[kind] += 1
    return out, counts


# --- the run ---------------------------------------------------------------------------------------------


class _Services:
    """The three services as processes, peers of this process's router session."""

    NAMES = ("segmenter", "recognizer", "labeler")

    def __init__(self, store: Path):
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.bus = ZenohBus(BusConfig(mode="router", listen=[self.endpoint], multicast_scouting=False))
        self.logs = Path(tempfile.mkdtemp(prefix="ws-bench-chaos-"))
        py = [sys.executable, "-m", "weaksight.cli"]
        bus = ["--connect", self.endpoint, "--no-multicast", "--mode", "peer", "--listen", "tcp/127.0.0.1:0"]
        sets = {
            "segmenter": [f"camera={CAMERA}", f"outbox={store / 'segmenter-outbox'}"],  # not in the cwd
            "recognizer": [f"camera={CAMERA}", "fetch_deployed_on_start=false", "net.arch=lite"],
            "labeler": [
                f"camera={CAMERA}",
                f"store={store}",
                "web=false",
                "features=false",
                "settings.durability=normal",
            ],
        }
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self.procs: dict[str, subprocess.Popen] = {}
        for name in self.NAMES:
            args = [*py, name, "run", *bus, "--instance", f"chaos-{name}"]
            for s in sets[name]:
                args += ["--set", s]
            self.procs[name] = spawn(args, self.logs / f"{name}.log", env)

    def wait_alive(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            alive = {k.split("/")[-2] for k in self.bus.alive(self.bus.keys.alive())}
            if alive >= set(self.NAMES):
                return
            dead = [n for n, p in self.procs.items() if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                raise RuntimeError(f"services not up (dead: {dead}); logs in {self.logs}")
            time.sleep(0.2)

    def status(self, name: str) -> ServiceStatus:
        return self.bus.request_one(self.bus.keys.status(name, f"chaos-{name}"), None, ServiceStatus, 5.0)

    def close(self) -> None:
        stop_all(self.procs.values())
        self.bus.close()


def _wait(cond: Callable[[], bool], limit: float) -> float | None:
    """Seconds until cond() held (polled every 20 ms), or None if not within `limit`."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit:
        if cond():
            return time.monotonic() - t0
        time.sleep(0.02)
    return None


def run_chaos_bench(quick: bool = False, per_key: int | None = None, seed: int = 0) -> dict[str, Any]:
    from bench.chaos_checks import after_flood, flood_plan

    n = per_key or (1000 if quick else 10_000)
    store = Path(tempfile.mkdtemp(prefix="ws-bench-chaos-store-"))
    svc = _Services(store)
    rows: list[dict[str, Any]] = []
    try:
        svc.wait_alive()
        tmpl = _templates()
        plan = flood_plan(svc.bus)
        rss0 = {name: _rss_mb(p.pid) for name, p in svc.procs.items()}
        before = {name: svc.status(name) for name in svc.NAMES}
        sent_kinds: dict[str, dict[str, int]] = {}
        t0 = time.perf_counter()
        for key, (msg_kind, how, _targets) in plan.items():
            data, counts = payloads(tmpl[msg_kind], n, seed)
            sent_kinds[key] = counts
            if how == "stream":
                pub = svc.bus.session.declare_publisher(
                    key, congestion_control=svc.bus._z.CongestionControl.BLOCK
                )
                for d in data:
                    pub.put(d)
                pub.undeclare()
            else:
                for d in data:
                    svc.bus.request_raw(key, d, 10.0)
        flood_s = time.perf_counter() - t0
        rows = after_flood(svc, plan, n, before, rss0, tmpl, sent_kinds, _wait, _rss_mb)
    finally:
        svc.close()
    ok = all(r["ok"] for r in rows)
    return {
        "rows": rows,
        "per_key": n,
        "keys": len({r["key"] for r in rows}),
        "flood_s": round(flood_s, 2) if rows else None,
        "all_ok": ok,
        "max_rss_growth_mb": max((r["rss_growth_mb"] for r in rows), default=None),
        "max_valid_latency_s": max((r["valid_s"] or math.inf for r in rows), default=None),
        "logs": str(svc.logs),
    }
