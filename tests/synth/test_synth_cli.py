"""`weaksight synth` commands and `weaksight bench synth`, on tiny sizes."""

import json

import cv2
import numpy as np
from typer.testing import CliRunner

from bench.synth import run_synth_bench
from common.categories import CATEGORIES
from common.dataset import VideoReader, find_videos
from synth.cli import app

runner = CliRunner()


def test_scenes_writes_a_dataset_of_train_and_test_videos(tmp_path):
    out = tmp_path / "ds"
    res = runner.invoke(
        app,
        [
            "scenes",
            "--out",
            str(out),
            "--videos",
            "1",
            "--test-videos",
            "1",
            "--seed",
            "3",
            "--frames",
            "2",
            "--objects",
            "3",
            "--width",
            "80",
            "--height",
            "60",
        ],
    )
    assert res.exit_code == 0, res.output
    videos = find_videos(out)
    assert len(videos) == len(CATEGORIES) + 1
    summary = json.loads((out / "dataset.json").read_text())
    assert summary["num_videos"] == 11 and summary["num_frames"] == 22
    for v in videos:
        r = VideoReader(v)
        assert len(r) == 2 and r.intrinsics.width == 80
        cats = {i["category"] for i in r.manifest.instances}
        if r.manifest.split == "train":
            assert len(cats) == 1 and v.name.startswith(next(iter(cats)))
        else:
            assert len(cats) == 3


def test_meshes_then_views_then_preview(tmp_path):
    res = runner.invoke(app, ["meshes", "--out", str(tmp_path / "meshes"), "--per-category", "1"])
    assert res.exit_code == 0, res.output
    plys = sorted((tmp_path / "meshes").rglob("*.ply"))
    assert len(plys) == len(CATEGORIES) and {p.parent.name for p in plys} == set(CATEGORIES)
    res = runner.invoke(
        app,
        [
            "views",
            "--meshes",
            str(tmp_path / "meshes"),
            "--out",
            str(tmp_path / "views"),
            "--num-points",
            "3000",
        ],
    )
    assert res.exit_code == 0, res.output
    index = json.loads((tmp_path / "views" / "index.json").read_text())
    assert index["classes"] == sorted(CATEGORIES)
    depth = np.load(tmp_path / "views" / index["files"]["cans"][0])["depth"]
    assert depth.shape == (30, 224, 224) and depth.dtype == np.float32 and (depth > 0).any()
    assert (tmp_path / "views" / "cans_views.png").exists()


def test_preview_contact_sheet_and_objects_sheet(tmp_path):
    from synth import generate_video

    v = generate_video(
        tmp_path / "v", split="test", num_objects=3, num_frames=3, seed=1, width=160, height=120
    )
    res = runner.invoke(
        app,
        [
            "preview",
            str(v),
            "--out",
            str(tmp_path / "sheet.png"),
            "--rows",
            "2",
            "--objects",
            str(tmp_path / "objects.png"),
            "--per-category",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[1] == 4 * 320 and sheet.shape[0] > 2 * 200  # colour | depth | instance | category
    objects = cv2.imread(str(tmp_path / "objects.png"))
    assert objects.shape[0] == len(CATEGORIES) * 160
    assert objects.std() > 10  # not blank
    res = runner.invoke(app, ["preview"])
    assert res.exit_code != 0


def test_bench_returns_measured_figures(tmp_path):
    r = run_synth_bench(
        width=160, height=120, render_frames=2, video_frames=3, num_objects=3, out_dir=tmp_path
    )
    assert r["render_ms"]["median"] > 0 and r["video_write_s"] > 0
    assert set(r["render_parts_wall_median_ms"]) == {"cast", "shade", "sensor"}
    assert len(list((tmp_path / "bench_video" / "color").glob("*.png"))) == 3
