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
from fixtures.paths import REPO_ROOT

from weaksight.demo.report import SUMMARY_KEYS

ROOT = REPO_ROOT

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
    live = res["live"]
    # every test frame answered, except those the keep-newest rule skipped on a loaded machine (counted)
    missing = live["frames_sent"] - live["semantic_results"]
    assert live["semantic_results"] > 0 and 0 <= missing <= live["segmenter_skipped"] + live["recognizer_skipped"]
    # the test replay ran on the fine-tuned model the trainer announced, not the pretrained default
    assert res["live"]["models_seen"] == [res["training"]["model_version"]]


def test_self_training_round_propagated_on_the_fine_tuned_features(demo_run) -> None:
    out, _ = demo_run
    res = json.loads((out / "results.json").read_text())
    (rnd,) = res["self_training"]
    first = res["training_rounds"][0]["model_version"]
    # round 1 propagated on the first fine-tuned model's features and trained the model the test ran on
    assert rnd["features_of"] == first != rnd["trained_model"] == res["training"]["model_version"]
    assert rnd["gp_labels"] >= 0 and rnd["unlabelled_proposals"] > 0
    assert rnd["labeler_report"]["feature_model"] == first


def test_summary_holds_real_numbers(demo_run) -> None:
    out, _ = demo_run
    res = json.loads((out / "results.json").read_text())
    s = res["summary"]
    assert tuple(s) == SUMMARY_KEYS  # the report contract's figures, in its order
    for k in ("ours", "baseline"):
        f, (lo, hi) = s[f"{k}_instance_f"], s[f"{k}_instance_f_ci95"]
        assert 0.0 <= lo <= f <= hi <= 1.0, (k, lo, f, hi)
    # above chance: test_table_has_real_numbers checks the micro F (steadier than the mean on 1 test video)
    assert s["ours_instance_f"] > 0.0, s
    for k in ("ours_pixel_f", "baseline_pixel_f", "oracle_instance_f"):
        assert 0.0 <= s[k] <= 1.0, (k, s[k])
    # GP figures are measured (live or by the offline check) or None, never a placeholder
    for k in ("gp_precision", "gp_labelled_share", "gp_precision_controlled"):
        assert s[k] is None or 0.0 <= s[k] <= 1.0, (k, s[k])
    assert s["gp_precision_controlled"] is not None or s["gp_precision"] is not None
    # without capture control the headline GP figures are the last propagation's (the labels the deployed
    # model was trained on), the first round's stay in the note
    (rnd,) = res["self_training"]
    assert not res["propagation"]["controlled"] and rnd["gp_precision"] is not None
    assert (s["gp_precision"], s["gp_labelled_share"]) == (rnd["gp_precision"], rnd["labelled_share"])
    assert "self-training round 1" in res["summary_notes"]["gp_precision"]
    # the counts agree with facts counted elsewhere: the demo's labels per category, the labeler's own
    # report of its first propagation (trained on the manual labels, decided every other proposal), and the
    # test world the config asked for
    assert s["manual_labels"] == sum(res["labelling"]["per_category"].values()) > 0
    gp = res["propagation"]["labeler_report"]
    assert s["manual_labels"] == gp["n_train"]
    assert s["unlabelled_proposals"] == gp["n_proposals"] > 0
    cfg = res["config"]
    per_video = cfg["test_objects_per_video"] or cfg["objects_per_video"]
    assert s["test_objects"] == cfg["test_videos"] * per_video > 0
    assert s["wall_s"] > 0


def test_live_results_fuse_each_objects_views_and_both_systems_are_scored_per_frame(demo_run) -> None:
    out, _ = demo_run
    res = json.loads((out / "results.json").read_text())
    tf = res["track_fusion"]
    assert tf["enabled"] and 0 < tf["fused"] <= tf["results"] and tf["mean_views"] > 1, tf
    sc = res["scores"]
    for k in ("ours", "baseline", "ours_per_frame", "baseline_per_frame"):
        assert 0.0 <= sc[k]["mean"]["instance"]["f"] <= 1.0, k
    assert "frame by frame (no temporal fusion)" in (out / "results.md").read_text()


def test_learning_curve_and_loss_plot_are_written(demo_run) -> None:
    out, _ = demo_run
    curve = json.loads((out / "curve.json").read_text())
    assert curve["budgets"] == [1, 2]
    for name in ("weaksight", "baseline", "gpc"):
        pts = curve["systems"][name]
        assert [p["budget"] for p in pts] == [1, 2], name
        for p in pts:
            lo, hi = p["instance_f_ci95"]
            assert 0.0 <= lo <= p["instance_f"] <= hi <= 1.0, (name, p)
    assert (out / "curve.png").stat().st_size > 1000
    assert (out / "loss.png").stat().st_size > 1000
    assert "![learning curve](curve.png)" in (out / "results.md").read_text()


def test_eval_curve_command_runs_on_the_demo_output(demo_run, tmp_path) -> None:
    """`weaksight eval curve` offline on the tiny run's stored proposals and test sets (one budget)."""
    out, _ = demo_run
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "weaksight.cli", "eval", "curve", str(out), "--budgets", "1",
         "--iterations-scale", "0.05", "--n-boot", "200", "--out", str(tmp_path)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    curve = json.loads((tmp_path / "curve.json").read_text())
    assert [p["budget"] for p in curve["systems"]["gpc"]] == [1]
    assert (tmp_path / "curve.png").is_file()
