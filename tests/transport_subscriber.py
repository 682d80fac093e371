"""A stand-alone frame subscriber for the transport tests: `python tests/transport_subscriber.py --listen EP ...`.

Receives `--count` Frames (RELIABLE) and prints one JSON line: seqs, shapes, cameras, loss counters."""

from __future__ import annotations

import argparse
import json
import sys
import time

from common.bus import BusConfig, Delivery, ZenohBus
from common.messages import Frame


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--prefix", required=True)
    ap.add_argument("--camera", default="cam0")
    ap.add_argument("--count", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=60.0)
    a = ap.parse_args()
    cfg = BusConfig(listen=a.listen, connect=a.connect, multicast_scouting=False, prefix=a.prefix)
    with ZenohBus(cfg) as bus:
        sub = bus.subscribe(bus.keys.frame(a.camera), Frame, Delivery.RELIABLE, depth=16)
        print(json.dumps({"ready": True}), flush=True)
        got, deadline = [], time.monotonic() + a.timeout
        while len(got) < a.count and time.monotonic() < deadline:
            f = sub.recv(0.5)
            if f is not None:
                got.append(f)
        out = {
            "seqs": [f.seq for f in got],
            "shapes": [list(f.depth.shape) for f in got],
            "cameras": sorted({f.camera_id for f in got}),
            "lost": sub.stats.lost,
            "dropped": sub.stats.dropped,
        }
        print(json.dumps(out), flush=True)
    return 0 if len(got) == a.count else 1


if __name__ == "__main__":
    sys.exit(main())
