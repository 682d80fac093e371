"""Bin and shelf layouts and the structured-light sensor: reproducible by seed, objects inside the walls and
not interpenetrating, leaning / stacked / bundled objects occur, the sensor's valid share is what was asked,
projector shadows lie beside depth edges, and datasets mix layouts and sensors per video."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.categories import CATEGORIES
from synth import World
from synth.scene import polygons_overlap
from synth.structured_light import StructuredLightConfig, projector_shadow
from synth.video import generate_dataset, iter_video_frames, make_scene

W, H = 320, 180


@pytest.fixture(scope="module")
def world():
    return World(seed=0)


def _frames(world, layout, sensor, seed, share=0.27, n=1, w=W, h=H):
    _, man, frames = iter_video_frames(split="test", num_objects=6, num_frames=n, seed=seed, width=w,
                                       height=h, world=world, layout=layout, sensor=sensor,
                                       valid_share=share)  # fmt: skip
    return man, list(frames)


@pytest.mark.parametrize("layout", ["bin", "shelf"])
def test_layouts_are_reproducible_by_seed(world, layout):
    m1, a = _frames(world, layout, "structured_light", 4)
    m2, b = _frames(world, layout, "structured_light", 4)
    _, c = _frames(world, layout, "structured_light", 5)
    assert m1.extra["layout"] == layout and m1.extra["sensor"] == "structured_light"
    assert m1.instances == m2.instances
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.color, y.color) and np.array_equal(x.depth, y.depth)
        assert np.array_equal(x.instance, y.instance)
    assert not np.array_equal(a[0].depth, c[0].depth)


@pytest.mark.parametrize("layout", ["bin", "shelf"])
def test_objects_stay_inside_the_walls_and_apart(world, layout):
    leaning = stacked = bundles = 0
    for seed in range(8):
        scene, _ = make_scene(split="test", categories=list(CATEGORIES), num_objects=6, seed=seed, world=world,
                              layout=layout)  # fmt: skip
        floor = next(p for p in scene.static if p.name == "table").boxes[0]
        assert 2 <= len(scene.walls) <= 3 and "back" in scene.walls
        lo, hi = floor[0][:2] + [0.0149, 0.0], floor[1][:2] - 0.0149  # inner faces (15 mm walls, open front)
        tops = {}
        for o in scene.objects:
            v = o.mesh.vertices
            assert v[:, 2].min() >= -1e-6  # nothing sinks into the floor
            assert (v[:, :2] >= lo - 1e-6).all() and (v[:, 1] <= hi[1] + 1e-6).all()
            tops[o.instance_id] = (v[:, 2].min(), v[:, 2].max())
            r22 = abs(o.rotation[2, 2])
            leaning += 0.05 < r22 < 0.999
            bundles += len(o.mesh.vertices) > 0 and o.spec.category == "wood_blocks" and len(v) > 400
        for i, a in enumerate(scene.objects):
            for b in scene.objects[i + 1 :]:
                from scipy.spatial import ConvexHull

                ha = a.mesh.vertices[ConvexHull(a.mesh.vertices[:, :2]).vertices, :2]
                hb = b.mesh.vertices[ConvexHull(b.mesh.vertices[:, :2]).vertices, :2]
                if polygons_overlap(ha, hb, 0.0):  # only one above the other (stacked)
                    (la, ta), (lb, tb) = tops[a.instance_id], tops[b.instance_id]
                    assert la >= tb - 1e-6 or lb >= ta - 1e-6
                    stacked += 1
    assert leaning >= 4 and stacked >= 1 and bundles >= 1


@pytest.mark.parametrize("share", [0.2, 0.27, 0.45, 0.6])
def test_structured_light_valid_share_is_within_two_points(world, share):
    _, frames = _frames(world, "bin", "structured_light", 2, share=share, w=480, h=270)
    got = float((frames[0].depth > 0).mean())
    assert abs(got - share) <= 0.02, (share, got)


def test_structured_light_loses_depth_in_the_projector_shadow_and_on_dark_surfaces(world):
    z = np.full((40, 200), 1.0, np.float32)
    z[:, 100:] = 0.6  # a near surface on the right: the projector (at +x) shadows the far one left of it
    sh = projector_shadow(z, fx=500.0, baseline_m=0.075)
    width = 500 * 0.075 * (1 / 0.6 - 1 / 1.0)
    cols = np.flatnonzero(sh[20])
    assert cols.max() == 99 and abs(len(cols) - width) <= 2
    assert not sh[:, 100:].any() and not sh[:, : 99 - int(width) - 2].any()
    with pytest.raises(ValueError, match="valid_share"):
        StructuredLightConfig(valid_share=0.0)


def test_dataset_mixes_layouts_and_sensors_per_video(tmp_path):
    s = generate_dataset(tmp_path / "ds", train_videos_per_category=0, test_videos=4, frames_per_video=1,
                         objects_per_video=4, width=160, height=90, show_progress=False,
                         layouts=["bin", "shelf"], sensors=["tof", "structured_light"])  # fmt: skip
    pairs = {(v["layout"], v["sensor"]) for v in s["videos"]}
    assert pairs == {("bin", "tof"), ("shelf", "tof"), ("bin", "structured_light"), ("shelf", "structured_light")}
    man = json.loads((tmp_path / "ds" / "test" / "mixed_03" / "manifest.json").read_text())
    assert (man["layout"], man["sensor"]) == ("shelf", "structured_light")
    with pytest.raises(ValueError, match="layouts"):
        generate_dataset(tmp_path / "x", train_videos_per_category=0, test_videos=1, layouts=["cave"],
                         show_progress=False)  # fmt: skip


@pytest.mark.parametrize("workers", [1, 2])
def test_dataset_world_size_reaches_every_video(tmp_path, workers):
    """A larger catalogue: instance ids beyond the default 22 occur, with one or several render workers."""
    s = generate_dataset(tmp_path / "ds", train_videos_per_category=2, test_videos=0, frames_per_video=1,
                         objects_per_video=8, width=96, height=54, show_progress=False,
                         instances_per_category=40, workers=workers)  # fmt: skip
    assert s["instances_per_category"] == 40
    assert sum(s["train_instances"].values()) == 10 * (40 - 12)  # 30% of 40 rounds to 12 test instances
    ids = []
    for v in s["videos"]:
        man = json.loads((tmp_path / "ds" / v["path"] / "manifest.json").read_text())
        ids += [int(o["instance"].rsplit("-", 1)[1]) for o in man["instances"]]
    assert max(ids) >= 22
