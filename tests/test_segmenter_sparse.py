"""Sparse structured-light depth and walls: an object leaning on a bin's wall is one proposal and the wall
none (dense and with a 25% dot pattern), and no depth coverage from 0% to 100% crashes or hangs a frame."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import CameraIntrinsics, Frame
from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals
from synth.camera import kinect_intrinsics, look_at
from synth.layouts import LayoutConfig, _rodrigues, _static
from synth.meshes import box
from synth.objects import World
from synth.render import SceneRenderer
from synth.scene import PlacedObject, Scene, SceneConfig
from synth.structured_light import StructuredLightConfig
from synth.testscenes import render, tabletop_scene

W, H = 640, 360
WALL_Y = 0.2  # the back wall's inner face


def _leaning_scene() -> Scene:
    """A 22 x 4 x 16 cm block on a bin's floor, tilted 15 degrees back onto the back wall."""
    spec = World(seed=0).instances("wood_blocks", "train")[0]
    m = box([0.22, 0.04, 0.16], 1).translated([0, 0, 0.08])
    R = _rodrigues(np.array([-1.0, 0.0, 0.0]), np.deg2rad(15))  # top towards +y (the wall)
    v = m.vertices @ R.T
    t = np.array([0.0, WALL_Y - 0.0005 - v[:, 1].max(), -v[:, 2].min()])
    obj = PlacedObject(1, spec, m.transformed(R, t), R, t)
    static = _static(np.random.default_rng(1), LayoutConfig(), 0.56, 0.4, 0.2, ["back", "left", "right"])
    return Scene([obj], static, SceneConfig(), layout="bin", walls=["back", "left", "right"])


def _frame(sensor=None, noise: bool = False) -> tuple[Frame, np.ndarray]:
    k = kinect_intrinsics(W, H)
    r = SceneRenderer(_leaning_scene(), k, light_seed=3, sensor=sensor)
    res = r.render(look_at([0.0, -0.45, 0.42], [0.0, 0.05, 0.06]), np.random.default_rng(0), noise=noise)
    intr = CameraIntrinsics(width=W, height=H, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy)
    return Frame(camera_id="t", seq=0, intrinsics=intr, color=res.color, depth=res.depth_mm()), res.instance


@pytest.mark.parametrize("sensor", [None, StructuredLightConfig(valid_share=0.25)], ids=["dense", "dots25"])
def test_object_leaning_on_a_wall_is_one_proposal_and_the_wall_none(sensor):
    frame, inst = _frame(sensor, noise=sensor is not None)
    if sensor is not None:
        assert abs(float((frame.depth > 0).mean()) - 0.25) < 0.02
    ps = Segmenter(SegmenterConfig(time_budget_ms=30000)).process(frame)
    assert ps.status == "ok", ps.error
    pred = labels_from_proposals(ps)
    obj = inst == 1
    hits = [p.index + 1 for p in ps.proposals if (obj & (pred == p.index + 1)).sum() > 0.05 * obj.sum()]
    assert len(hits) == 1  # one proposal, not split
    m = pred == hits[0]
    assert (m & obj).sum() / (m | obj).sum() > 0.7
    if sensor is None:  # nothing else: the walls and the floor are support, not proposals
        assert ((pred > 0) & (pred != hits[0])).sum() < 0.01 * pred.size


def test_the_wall_is_not_a_proposal_under_a_dot_pattern():
    # the back wall is split in two by the leaning block and has the room floor (noisy, far) seen past it
    frame, inst = _frame(StructuredLightConfig(valid_share=0.25), noise=True)
    pred = labels_from_proposals(Segmenter(SegmenterConfig(time_budget_ms=30000)).process(frame))
    assert ((pred > 0) & (inst == 0)).sum() < 0.01 * pred.size


def test_the_paper_rule_stays_available():
    frame, _ = _frame(None)
    ps = Segmenter(SegmenterConfig(method="paper", time_budget_ms=30000)).process(frame)
    assert ps.method == "paper" and ps.status in ("ok", "empty")


@pytest.mark.parametrize("coverage", [0.0, 0.01, 0.05, 0.25, 0.6, 1.0])
def test_no_coverage_crashes_or_hangs_a_frame(coverage):
    frame, _ = render(tabletop_scene(5, seed=2), width=480, height=270, noise_m=0.001, seed=1)
    depth = frame.depth.copy()
    if coverage < 1.0:
        keep = np.random.default_rng(0).random(depth.shape) < coverage
        depth[~keep] = 0
    else:
        depth[depth == 0] = depth.max()  # every pixel has a reading
    seg = Segmenter(SegmenterConfig(time_budget_ms=2000))
    ps = seg.process(frame.model_copy(update={"depth": depth}))
    assert ps.status in ("ok", "empty"), ps.error
    assert ps.timings_ms["total"] < 2000
    if coverage >= 0.25:
        assert len(ps.proposals) >= 3  # the objects are still found
    if coverage == 0.0:
        assert ps.status == "empty" and not ps.proposals
