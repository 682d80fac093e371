"""The GPU benchmark's smoke path on the CPU (`weaksight bench gpu --device cpu --quick`, and bench/gpu.sh with
--device cpu): every part runs, the script checks its environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from fixtures.paths import REPO_ROOT

from bench.gpu import run_gpu_bench


@pytest.mark.slow
def test_gpu_bench_runs_every_part_on_the_cpu() -> None:
    res = run_gpu_bench(device="cpu", quick=True, pipeline_seconds=2.0)
    assert res["device"] == "cpu"
    assert [r["precision"] for r in res["nets"]] == ["fp32"] and res["nets"][0]["proposals_per_s"] > 0
    assert res["training"] and all(r["samples_per_s"] > 0 for r in res["training"])
    assert res["gpc"]["fit_optimize_all_s"] > 0 and res["gpc"]["propagate_s"] > 0
    # the bench only opens its window once a first semantic result came back (quick mode raises TimeoutError
    # otherwise), so a row without "error" means bridge -> segmenter -> recognizer answered; inside the 2 s
    # window a loaded CPU may segment nothing (CI under a concurrent demo: 0 frames), so only the bridge's
    # publishing is asserted there
    row = res["pipeline"][0]
    assert "error" not in row and row["published"] > 0
    assert res["summary"]["paper_nets_best_proposals_per_s"] > 0


def test_cuda_without_a_gpu_is_a_clear_error() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(RuntimeError, match="sees no CUDA device"):
        run_gpu_bench(device="cuda", quick=True)


GPU_SH = REPO_ROOT / "bench" / "gpu.sh"


def _gpu_sh(*args: str, timeout: float) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHON": sys.executable}
    return subprocess.run(
        ["bash", str(GPU_SH), *args], env=env, capture_output=True, text=True, timeout=timeout
    )


def test_gpu_script_checks_its_environment_on_the_cpu() -> None:
    ok = _gpu_sh("--device", "cpu", "--check", timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "gpu.sh: ready" in ok.stdout and f"at {sys.executable}" in ok.stdout
    bad = _gpu_sh("--device", "tpu9", "--bogus", timeout=30)
    assert bad.returncode == 2 and "unknown argument '--device'" not in bad.stderr
    assert "unknown argument '--bogus'" in bad.stderr


def test_gpu_script_refuses_cuda_without_a_gpu() -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    res = _gpu_sh("--check", timeout=120)
    assert res.returncode == 1 and "sees no CUDA device" in res.stderr


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_gpu_script_runs_the_whole_bench_on_the_cpu(tmp_path) -> None:
    out = tmp_path / "gpu.json"
    res = _gpu_sh("--device", "cpu", "--quick", "--json", str(out), timeout=840)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    figures = json.loads(out.read_text())["figures"]
    assert figures["device"] == "cpu" and figures["nets"][0]["proposals_per_s"] > 0
    assert (
        figures["training"] and figures["gpc"]["propagate_s"] > 0 and figures["pipeline"][0]["published"] > 0
    )
