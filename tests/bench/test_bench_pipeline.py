"""`weaksight bench pipeline --quick`: every stage in its own process, results come out (no figure asserted)."""

from __future__ import annotations

import pytest

from bench.pipeline import run_pipeline_bench
from services.bridge.core import SourceError, SourceOptions, open_source
from services.bridge.preload import preload

SHARED = "shared:realsense-tabletop"


def test_preloaded_source_gives_the_same_stream_as_the_source() -> None:
    try:
        direct = list(open_source(SHARED, SourceOptions(loop=True, max_frames=12, stride=2)))
    except SourceError as e:
        pytest.skip(f"no shared data here: {e}")
    cached = list(preload(open_source(SHARED, SourceOptions(loop=True, max_frames=12, stride=2))))
    assert [f.seq for f in cached] == [f.seq for f in direct] == list(range(12))
    assert [f.frame_index for f in cached] == [f.frame_index for f in direct]
    assert all(
        (a.depth == b.depth).all() and (a.color == b.color).all() for a, b in zip(cached, direct, strict=True)
    )


def test_quick_pipeline_bench_produces_semantic_results(tmp_path) -> None:
    res = run_pipeline_bench(quick=True, data_dir=tmp_path)
    (row,) = res["rows"]
    assert row["cameras"] == 1 and row["errors"] == 0
    assert row["published"] > 0 and row["segmented"] > 0 and row["recognised"] > 0
    assert row["results_per_s"] > 0 and row["latency_median_ms"] > 0
    # every set the segmenter made is accounted for: recognised, dropped by keep-newest, or in flight; the
    # segmenter publishes reliably (BLOCK), so no sequence number may be missing at the recognizer
    assert row["recognised"] + row["recognizer_dropped"] <= row["segmented"] + 2
    assert row["recognizer_gaps"] == 0
    assert row["cpu_ms_per_result_segmenter"] > 0 and row["cpu_ms_per_result_recognizer"] > 0


def test_quick_live_first_bench_holds_the_feature_load_back(tmp_path) -> None:
    from bench.pipeline import run_live_first_bench

    (on,) = run_live_first_bench(quick=True, data_dir=tmp_path)["rows"]
    assert on["run"] == "load, live-first on" and on["results"] > 0 and on["errors"] == 0
    assert on["feature_crops_per_s"] > 0 and on["feature_errors"] == 0
    # back to back, some of the load's batches find a frame in progress and wait for it
    assert on["feature_batches_waited"] > 0
