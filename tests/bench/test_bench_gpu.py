"""The GPU benchmark's smoke path on the CPU (`weaksight bench gpu --device cpu --quick`): every part runs."""

from __future__ import annotations

import pytest

from bench.gpu import run_gpu_bench


@pytest.mark.slow
def test_gpu_bench_runs_every_part_on_the_cpu() -> None:
    res = run_gpu_bench(device="cpu", quick=True, pipeline_seconds=2.0)
    assert res["device"] == "cpu"
    assert [r["precision"] for r in res["nets"]] == ["fp32"] and res["nets"][0]["proposals_per_s"] > 0
    assert res["training"] and all(r["samples_per_s"] > 0 for r in res["training"])
    assert res["gpc"]["fit_optimize_all_s"] > 0 and res["gpc"]["propagate_s"] > 0
    # the bench only opens its window once a first semantic result came back (else TimeoutError); the paper
    # nets on a loaded CPU may then give none inside a 2 s window, so only the stages' work is checked here
    assert res["pipeline"][0]["published"] > 0 and res["pipeline"][0]["segmented"] > 0
    assert res["summary"]["paper_nets_best_proposals_per_s"] > 0


def test_cuda_without_a_gpu_is_a_clear_error() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(RuntimeError, match="sees no CUDA device"):
        run_gpu_bench(device="cuda", quick=True)
