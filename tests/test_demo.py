"""The shortened demo end to end (deploy/demo/tiny.toml): every service as its own OS process over Zenoh,
with the segmenter SIGKILLed in the middle of the training replay. The launcher must restart it and the demo
must still produce the paper's table with real numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("demo")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "weaksight.cli",
            "demo",
            "--config",
            str(ROOT / "deploy/demo/tiny.toml"),
            "--out",
            str(out),
            "--set",
            'kill_service="segmenter"',
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1500,
    )
    return out, proc


def test_demo_completes_and_writes_its_report(demo_run) -> None:
    out, proc = demo_run
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    for name in ("results.json", "results.md", "semantic_cloud.ply"):
        assert (out / name).is_file(), name
    assert list((out / "overlays").glob("*.png")), "no overlay images"
    assert "overall/ave." in (out / "results.md").read_text()


def test_killed_service_was_restarted(demo_run) -> None:
    out, proc = demo_run
    res = json.loads((out / "results.json").read_text())
    killed = res["killed"]
    assert killed["service"] == "segmenter"
    assert killed["restarts"] >= 1 and killed["alive_again"], killed


def test_table_has_real_numbers(demo_run) -> None:
    out, _ = demo_run
    res = json.loads((out / "results.json").read_text())
    chance = res["chance_level"]
    assert chance == pytest.approx(0.1)
    ours, base = res["scores"]["ours"], res["scores"]["baseline"]
    # the same test frames scored for both systems, with ground-truth objects in them
    assert ours["frames"] == base["frames"] > 0
    assert ours["total"]["instance"]["num_gt"] == base["total"]["instance"]["num_gt"] > 0
    assert ours["total"]["instance"]["num_pred"] > 0 and base["total"]["instance"]["num_pred"] > 0
    # weaksight recognises objects above chance (micro-averaged instance-wise F over all categories)
    assert ours["total"]["instance"]["f"] > chance, ours["total"]
    lab = res["labelling"]
    assert lab["manual_labels"] >= 10 and lab["manual_labels"] < lab["proposals"]
    assert res["live"]["semantic_results"] == res["live"]["frames_sent"] > 0
    # the test replay ran on the fine-tuned model the trainer announced, not the pretrained default
    assert res["live"]["models_seen"] == [res["training"]["model_version"]]
