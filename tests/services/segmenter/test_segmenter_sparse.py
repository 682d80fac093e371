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


def _shelf_frame(seed: int) -> tuple[Frame, np.ndarray]:
    """A 12 x 8 x 10 cm block on a shelf's board, seen from in front and a little above (the board at a
    grazing angle) through a 27% dot pattern."""
    spec = World(seed=0).instances("wood_blocks", "train")[0]
    m = box([0.12, 0.08, 0.10], 1).translated([0.05, 0.02, 0.05])
    obj = PlacedObject(1, spec, m, np.eye(3), np.zeros(3))
    walls = ["back", "left", "right"]
    static = _static(np.random.default_rng(seed), LayoutConfig.shelf(), 0.7, 0.38, 0.34, walls)
    scene = Scene([obj], static, SceneConfig(), layout="shelf", walls=walls)
    k = kinect_intrinsics(W, H)
    r = SceneRenderer(scene, k, light_seed=3, sensor=StructuredLightConfig(valid_share=0.27))
    res = r.render(look_at([0.0, -0.6, 0.15], [0.0, 0.05, 0.05]), np.random.default_rng(0), noise=True)
    intr = CameraIntrinsics(width=W, height=H, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy)
    return Frame(camera_id="t", seq=0, intrinsics=intr, color=res.color, depth=res.depth_mm()), res.instance


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_object_on_a_shelf_board_seen_at_a_grazing_angle(seed):
    frame, inst = _shelf_frame(seed)
    pred = labels_from_proposals(Segmenter(SegmenterConfig(time_budget_ms=30000)).process(frame))
    obj = inst == 1
    best = max(((pred == k) & obj).sum() / ((pred == k) | obj).sum() for k in np.unique(pred[obj]) if k > 0)
    assert best > 0.8  # the block is one proposal
    assert ((pred > 0) & ~obj).mean() < 0.05  # the board, the walls and the cabinet are support


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "numba"])
def test_grazing_steps_join_a_board_and_keep_a_depth_jump(compiled):
    """Cells 3 cm apart in a row of equal steps (a board at a grazing angle) are distance-connected, a 3 cm
    jump between 1 cm steps is not; the numba kernels and the numpy code agree."""
    from services.segmenter.connect import refined_links
    from services.segmenter.normals import block_normals

    h, w = 6, 12
    z = np.tile(0.5 + 0.03 * np.arange(w, dtype=np.float32), (h, 1))  # 3 cm steps along the row
    z2 = np.tile(0.5 + 0.01 * np.arange(w, dtype=np.float32), (h, 1))
    z2[:, 6:] += 0.03  # a jump in the middle of 1 cm steps
    y = np.tile(0.01 * np.arange(h, dtype=np.float32)[:, None], (1, w))
    x = np.tile(0.01 * np.arange(w, dtype=np.float32), (h, 1))
    cfg = SegmenterConfig()
    for zz, want in ((z, True), (z2, False)):
        pts = (x, y, zz)
        nrm = block_normals(pts, np.ones((h, w), bool), 0.02, compiled=compiled, grazing=2.0)
        assert np.isfinite(nrm[0][:, 1:-1]).all()  # (the end cells have one step only: no normal)
        _, dh, _, _ = refined_links(
            pts, nrm, np.zeros((h, w), np.float32), cfg, compiled=compiled, grazing=2.0
        )
        assert bool(dh[:, 5].all()) is want
        _, dh0, _, _ = refined_links(
            pts, nrm, np.zeros((h, w), np.float32), cfg, compiled=compiled, grazing=0
        )
        assert not dh0[:, 5].any()


def test_dot_patterns_are_told_from_a_dense_sensor_s_holes():
    from services.segmenter.cells import dot_pattern

    rng = np.random.default_rng(0)
    dots = (rng.random((540, 960)) < 0.27).astype(np.float32)
    share = dots.reshape(60, 9, 120, 8).mean((1, 3))
    holes = np.ones((60, 120), np.float32)
    holes[10:30, 20:50] = 0  # a dark object without depth
    holes[40:, :] = 0.5  # and a far noisy band
    assert dot_pattern(share) and not dot_pattern(holes)


def _grid_cells(lab: np.ndarray, dots: bool = True):
    """Cells of a flat grid 1 cm apart at 0.5 m (the floor z = 0.5 m faces the camera) and a Kept over `lab`."""
    from services.segmenter.cells import Cells
    from services.segmenter.grow import Kept

    h, w = lab.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32) * 0.01
    z = np.full((h, w), 0.5, np.float32)
    cells = Cells(8, np.full((h, w), 0.27, np.float32), z, np.zeros((h, w), np.float32), np.ones((h, w), bool),
                  (x, y, z), fx=800.0, sparse=True, dots=dots)  # fmt: skip
    sel = (lab > 0).ravel()
    keep = np.zeros(lab.max() + 1, bool)
    keep[1:] = True
    return cells, Kept(keep, sel, lab.ravel()[sel])


def test_stripes_and_plane_remnants_are_dropped_under_a_dot_pattern():
    """A one-cell-tall row (a board seen at a grazing angle falls apart in them) goes, a block stays; a
    cluster lying in a removed plane goes, one standing 5 cm in front of it stays; dense frames keep all."""
    from services.segmenter.grow import remnant_filter, stripe_filter
    from services.segmenter.planes import Plane

    lab = np.zeros((20, 30), np.int32)
    lab[2, 3:20] = 1  # a stripe
    lab[8:14, 5:12] = 2  # a block
    cells, kept = _grid_cells(lab)
    assert stripe_filter(kept, 3, cells, SegmenterConfig()).keep.tolist() == [False, False, True]
    dense, kept_d = _grid_cells(lab, dots=False)
    assert stripe_filter(kept_d, 3, dense, SegmenterConfig()).keep.tolist() == [False, True, True]
    on_it = Plane(np.array([0.0, 0.0, -1.0]), 0.5, 100)  # z = 0.5: cluster 2 lies in it
    before = Plane(np.array([0.0, 0.0, -1.0]), 0.55, 100)  # z = 0.55: 5 cm behind both
    assert remnant_filter(kept, 3, cells, [on_it], SegmenterConfig()).keep.tolist() == [False, False, False]
    assert remnant_filter(kept, 3, cells, [before], SegmenterConfig()).keep.tolist() == [False, True, True]


def test_colour_cuts_split_a_colour_edge_and_keep_specks_and_dark_cells():
    from services.segmenter.colour import colour_cuts

    h, w = 8, 12
    rgb = np.full((h, w, 3), (200, 80, 20), np.uint8)  # orange
    rgb[:, 6:] = (170, 150, 220)  # lilac from column 6: a glove on a cloth
    rgb[2, 2] = (20, 200, 40)  # a one-cell speck of texture
    rgb[6:, :] = (10, 5, 30)  # too dark to tell colours apart
    rgb[6:, 6:] = (5, 20, 10)
    eh, ev = np.ones((h, w - 1), bool), np.ones((h - 1, w), bool)
    ch, cv = colour_cuts(rgb, eh, ev, SegmenterConfig(colour_split=0.08))
    assert not ch[:6, 5].any()  # the edge between columns 5 and 6 is cut
    assert ch[:6, :5].all() and ch[:6, 6:].all() and ch[6:].all()  # speck and dark rows keep their links
    assert cv.all()
    off = colour_cuts(rgb, eh, ev, SegmenterConfig())
    assert off[0].all() and off[1].all()  # off by default
