"""`evaluate_segmentation` over a ground-truth folder (hand-made scenes), and the benchmark's smoke run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.dataset import Intrinsics, Manifest, VideoFrame, VideoWriter
from evaluation.segmentation import category_table, evaluate_segmentation, results_table
from services.segmenter.core import SegmenterConfig
from synth.testscenes import render, tabletop_scene


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("segdata")
    for v in range(2):
        frames = [
            render(tabletop_scene(4, seed=10 * v + i), width=480, height=270, noise_m=0.001, seed=i)
            for i in range(2)
        ]
        k = frames[0][0].intrinsics
        with VideoWriter(
            root / f"v{v}", Intrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy), Manifest(camera_id="t")
        ) as w:
            for i, (f, inst) in enumerate(frames):
                w.write(VideoFrame(i, f.color, f.depth, instance=inst, category=(inst > 0).astype(np.uint8)))
    return root


def test_evaluate_writes_json_overlays_and_scores(dataset, tmp_path):
    res = evaluate_segmentation(dataset, SegmenterConfig(), tmp_path, show_progress=False)
    assert set(res["videos"]) == {"v0", "v1"}
    o = res["overall"]
    assert o["frames"] == 4 and o["instance"]["num_gt"] == 16
    assert o["instance"]["f"] > 0.8 and o["uois"]["overlap_f"] > 0.8 and o["uois"]["boundary_f"] > 0.6
    saved = json.loads((tmp_path / "segmentation_eval_refined.json").read_text())
    assert saved["overall"]["instance"]["tp"] == o["instance"]["tp"]
    assert len(list(tmp_path.glob("overlay_refined_*.png"))) == 4
    paper = evaluate_segmentation(dataset, SegmenterConfig(method="paper"), None, show_progress=False)
    assert paper["overall"]["instance"]["f"] < o["instance"]["f"]  # the literal rule splits cans and balls
    table = results_table([res, paper])
    assert table.row_count == 12  # per method: 2 videos, 3 groups (layout, sensor, both), overall
    # per category (the fixture's category map: every object is a bottle): the same objects as overall
    cat = res["categories"]["bottles"]
    assert list(res["categories"]) == ["bottles"] and cat["objects"] == 16
    assert cat["instance"]["tp"] == o["instance"]["tp"] and cat["instance"]["num_gt"] == 16
    lost = cat["lost"]
    assert lost["missed"] + lost["split"] + lost["merged"] == 16 - cat["instance"]["tp"]
    assert cat["overlap"]["f"] > 0.8
    assert res["group_categories"]["layout=tabletop"]["bottles"] == cat
    assert saved["categories"]["bottles"]["objects"] == 16
    assert category_table([res, paper]).row_count == 2


def test_evaluate_refuses_a_folder_without_ground_truth(tmp_path):
    with pytest.raises(FileNotFoundError, match="ground truth"):
        evaluate_segmentation(tmp_path, SegmenterConfig(), None, show_progress=False)


@pytest.mark.slow
def test_bench_smoke():
    from bench.segmenter import run_segmenter_bench

    fig = run_segmenter_bench(quick=True, frames=1, repeats=1)
    methods = {(r["frames"], r["size"], r["method"]) for r in fig["rows"]}
    assert ("synthetic", "540x960", "dbscan") in methods and ("synthetic", "270x480", "refined") in methods
    assert fig["dbscan_over_refined"]["synthetic/540x960"] > 1
    assert all(r["median ms"] > 0 for r in fig["rows"])


def test_cli_relief_flag_turns_the_low_relief_stage_off(monkeypatch, tmp_path):
    from typer.testing import CliRunner

    import evaluation.segmentation as seg
    from evaluation.cli import app
    from services.segmenter.core import LOW_RELIEF, NO_RELIEF

    seen = []
    monkeypatch.setattr(seg, "evaluate_segmentation", lambda d, cfg, out, mf: seen.append(cfg) or {})
    monkeypatch.setattr(seg, "print_results", lambda results: None)
    args = ["segmentation", str(tmp_path), "--methods", "refined,paper", "--out", str(tmp_path)]
    assert CliRunner().invoke(app, args).exit_code == 0
    assert CliRunner().invoke(app, args + ["--no-relief"]).exit_code == 0
    relief, paper, plain, paper2 = seen
    assert relief.relief_sigmas == LOW_RELIEF["relief_sigmas"] and relief.support_keep_layers
    assert plain.relief_sigmas == NO_RELIEF["relief_sigmas"] and not plain.support_keep_layers
    assert paper.method == paper2.method == "paper"  # the paper method has no relief stage either way
