"""`weaksight bench transport`: the target check, and a short real run between two processes (slow)."""

from __future__ import annotations

import math

import pytest

from bench.transport import check_targets, run_transport_bench


def test_targets_are_checked_per_shm_setting():
    cpu = {"tx_cpu_ms": 1.0, "rx_cpu_ms": 0.5}
    rows = [
        {"transport": "zenoh", "shm": True, "fps": 700.0, "lat_median_ms": 1.5, **cpu},
        {"transport": "weaksight-raw", "shm": True, "fps": 600.0, "lat_median_ms": 2.0,
         "tx_cpu_ms": 1.5, "rx_cpu_ms": 1.2},
        {"transport": "weaksight-jpeg+png", "shm": True, "fps": 25.0, "lat_median_ms": 40.0, **cpu},
        {"transport": "zenoh", "shm": False, "fps": 300.0, "lat_median_ms": 5.0, **cpu},
        {"transport": "weaksight-raw", "shm": False, "fps": 290.0, "lat_median_ms": 7.0, **cpu},
    ]  # fmt: skip
    got = {(t["shm"], t["target"]): (t["value"], t["ok"]) for t in check_targets(rows)}
    assert got[(True, "raw fps >= 0.8 x zenoh")] == (0.86, True)
    assert got[(True, "raw median latency < 3 ms")] == (2.0, True)
    assert got[(True, "raw tx CPU/frame <= 2.0 x zenoh")] == (1.5, True)
    assert got[(True, "raw rx CPU/frame <= 2.0 x zenoh")] == (2.4, False)
    assert got[(True, "jpeg+png fps >= 30")] == (25.0, False)
    assert got[(False, "raw fps >= 1.0 x zenoh")] == (0.97, False)
    assert (False, "raw median latency < 3 ms") not in got  # the latency target is for shared memory
    assert (False, "jpeg+png fps >= 30") not in got


def test_bad_arguments():
    with pytest.raises(ValueError, match="transports: 'carrier-pigeon'"):
        run_transport_bench(transports=("carrier-pigeon",))
    with pytest.raises(ValueError, match="repeats: must be >= 1"):
        run_transport_bench(repeats=0)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_short_run_moves_frames_without_loss():
    res = run_transport_bench(
        quick=True, shm=(True,), transports=("zenoh", "weaksight-raw"), latency_frames=10, progress=False
    )
    rows = {r["transport"]: r for r in res["rows"]}
    for name in ("zenoh", "weaksight-raw"):
        r = rows[name]
        assert "error" not in r, r
        assert r["frames"] >= 2 and r["fps"] > 0 and math.isfinite(r["lat_median_ms"]) and r["lost"] == 0
        assert r["payload_MB"] == pytest.approx(2.59, abs=0.01)  # 540x960x3 + 540x960x2 bytes (+ header)
        assert r["tx_cpu_ms"] > 0 and r["rx_cpu_ms"] > 0
    assert {t["target"] for t in res["targets"]} == {
        "raw fps >= 0.8 x zenoh",
        "raw median latency < 3 ms",
        "raw tx CPU/frame <= 2.0 x zenoh",
        "raw rx CPU/frame <= 2.0 x zenoh",
    }
