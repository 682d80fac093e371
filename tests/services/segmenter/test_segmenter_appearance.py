"""Colour relief (services/segmenter/appearance.py) and the shelf's board as support: a cloth lying flat on a
bin's floor under a dot pattern comes back by its colour (and not without the stage), a patch of another plane's
colour, a shadow and a patch with nothing of its plane around stay plane, masks stop at the board's colour, and
a shelf's board with the room's floor far below it is support, not a proposal."""

from __future__ import annotations

import numpy as np
import pytest
from test_segmenter_sparse import H, W, _static

from common.messages import CameraIntrinsics, Frame
from services.segmenter.appearance import Tint, colour_relief_cells, trim_to_colour
from services.segmenter.cells import Cells
from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals
from services.segmenter.jit import HAVE_NUMBA
from services.segmenter.planes import Plane
from synth.camera import kinect_intrinsics, look_at
from synth.layouts import LayoutConfig
from synth.meshes import box
from synth.objects import World
from synth.render import SceneRenderer
from synth.scene import PlacedObject, Scene, SceneConfig
from synth.structured_light import StructuredLightConfig

CLOTH_THICKNESS_M = 0.0015  # below relief.py's 2 mm floor: no height test can see it


def _cloth_frame() -> tuple[Frame, np.ndarray]:
    """A 20 x 14 cm cloth, 1.5 mm thick, on a bin's floor, under a 25% dot pattern with sensor noise."""
    spec = World(seed=0).instances("cloth", "train")[0]
    mesh = box([0.20, 0.14, CLOTH_THICKNESS_M], 1).translated([0.0, -0.02, CLOTH_THICKNESS_M / 2])
    cloth = PlacedObject(1, spec, mesh, np.eye(3), np.zeros(3))
    static = _static(np.random.default_rng(1), LayoutConfig(), 0.56, 0.4, 0.2, ["back", "left", "right"])
    scene = Scene([cloth], static, SceneConfig(), layout="bin", walls=["back", "left", "right"])
    k = kinect_intrinsics(W, H)
    r = SceneRenderer(scene, k, light_seed=3, sensor=StructuredLightConfig(valid_share=0.25))
    res = r.render(look_at([0.0, -0.45, 0.42], [0.0, 0.05, 0.06]), np.random.default_rng(0), noise=True)
    intr = CameraIntrinsics(width=W, height=H, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy)
    return Frame(camera_id="t", seq=0, intrinsics=intr, color=res.color, depth=res.depth_mm()), res.instance


def _best_iou(pset, obj: np.ndarray) -> float:
    pred = labels_from_proposals(pset)
    return max(
        [(obj & (pred == p.index + 1)).sum() / (obj | (pred == p.index + 1)).sum() for p in pset.proposals]
        or [0.0]
    )


def test_a_flat_cloth_on_a_bin_floor_comes_back_by_its_colour():
    frame, inst = _cloth_frame()
    ps = Segmenter(SegmenterConfig(time_budget_ms=30000)).process(frame)
    assert ps.status == "ok", ps.error
    assert _best_iou(ps, inst == 1) > 0.9
    pred = labels_from_proposals(ps)
    assert ((pred > 0) & (inst == 0)).sum() < 0.002 * pred.size  # the bin stays support


@pytest.mark.parametrize(
    "off",
    [{"colour_relief_sigmas": 0.0}, {"relief_keep_share": 1.0}],
    ids=["no-colour-relief", "remnant-filter"],
)
def test_without_colour_relief_the_cloth_is_lost(off):
    # with the stage off, or with the remnant filter dropping clusters that are partly plane cells, the cloth
    # (within the floor's inlier distance and under its noise) is plane
    frame, inst = _cloth_frame()
    ps = Segmenter(SegmenterConfig(time_budget_ms=30000, **off)).process(frame)
    assert _best_iou(ps, inst == 1) < 0.1


def _grid_cells(rgb: np.ndarray) -> tuple[Cells, np.ndarray]:
    """Cells of a camera-facing floor at 1 m (every cell usable) with the given (h, w, 3) mean colours."""
    h, w = rgb.shape[:2]
    x, y = np.meshgrid(np.arange(w, dtype=np.float32) * 0.01, np.arange(h, dtype=np.float32) * 0.01)
    z = np.ones((h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    cells = Cells(8, ones, z, ones * 100, np.ones((h, w), bool), (x, y, z), 800.0, True, True, rgb)
    return cells, np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


GREEN, GREY, RED = (56, 110, 70), (100, 96, 92), (170, 60, 60)


def test_colour_relief_takes_back_unlike_cells_on_their_plane_only():
    h, w = 30, 40
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:] = GREEN
    rgb[:, 30:] = GREY  # another plane's surface: the room's floor past the bin's
    rgb[5:11, 5:11] = RED  # a cloth on the green floor
    rgb[15:21, 5:11] = GREY  # a grey patch on the green floor: the colour of the other plane
    rgb[22:28, 15:21] = np.array(GREEN) // 2  # a shadow: the floor's hue, darker
    rgb[0:6, 34:40] = RED  # red on the grey plane's corner, where the grey plane is not removed by plane 1
    cells, p = _grid_cells(rgb)
    floor = Plane(np.array([0.0, 0.0, -1.0]), 1.0, h * w)
    plane_id = np.zeros(h * w, np.int32)
    plane_id[(np.arange(h * w) % w) >= 30] = 1  # the grey part was removed by a second (parallel) plane
    plane_id[(np.arange(h * w) // w < 6) & (np.arange(h * w) % w >= 34)] = 0  # its corner by the first
    tint = colour_relief_cells(cells, p, np.arange(h * w), plane_id, [floor, floor], None, SegmenterConfig())
    expect = np.zeros((h, w), bool)
    expect[5:11, 5:11] = True
    assert (tint.cells == expect).all()
    assert (tint.plane[expect] == 0).all() and (tint.plane[~expect] == -1).all()


def test_colour_relief_is_off_at_zero_sigmas():
    rgb = np.zeros((30, 40, 3), np.uint8)
    rgb[:] = GREEN
    rgb[5:11, 5:11] = RED
    cells, p = _grid_cells(rgb)
    floor = Plane(np.array([0.0, 0.0, -1.0]), 1.0, 1200)
    cfg = SegmenterConfig(colour_relief_sigmas=0)
    assert not colour_relief_cells(
        cells, p, np.arange(1200), np.zeros(1200, np.int32), [floor], None, cfg
    ).cells.any()


@pytest.mark.parametrize("compiled", [True, False])
def test_trim_to_colour_unlabels_the_planes_colour_next_to_the_object(compiled: bool):
    s, h, w = 4, 10, 10
    color = np.zeros((h * s, w * s, 3), np.uint8)
    color[:] = GREEN
    color[8:24, 8:22] = RED  # the cloth's outline runs through the cells at columns 20-23
    lb = np.zeros((h, w), np.uint16)
    lb[2:6, 2:6] = 1  # its cluster: cells 2-5, pixels 8-23
    cells = np.zeros((h, w), bool)
    cells[2:6, 2:6] = True
    med = (np.array([[56, 110]]) / 236).astype(np.float32)
    tint = Tint(cells, np.where(cells, 0, -1).astype(np.int32), med, np.full((1, 2), 1e-3, np.float32))
    labels = np.zeros((h * s, w * s), np.uint16)
    labels[8:24, 8:24] = 1
    labels[30:34, 30:34] = 2  # another object's pixels of the floor's colour, away from the cloth: untouched
    out = trim_to_colour(labels.copy(), color, lb, tint, s, SegmenterConfig(compiled=compiled))
    assert (out[8:24, 8:22] == 1).all() and (out[8:24, 22:24] == 0).all()
    assert (out[30:34, 30:34] == 2).all()


def synth_test_frame(world_seed: int, video: int, layout: str) -> tuple[Frame, np.ndarray]:
    """Frame 0 of test video `video` of `weaksight synth scenes --seed world_seed --layouts bin,shelf
    --sensors structured_light --objects 8` (the generator's seeds), and its instance map."""
    from synth.video import iter_video_frames

    k, _, frames = iter_video_frames(
        split="test", num_objects=8, num_frames=1, seed=world_seed * 100003 + 50000 + video,
        world=World(seed=world_seed), layout=layout, sensor="structured_light", valid_share=0.27,
    )  # fmt: skip
    vf = next(frames)
    intr = CameraIntrinsics(width=960, height=540, fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy)
    return Frame(camera_id="t", seq=0, intrinsics=intr, color=vf.color, depth=vf.depth), vf.instance


def test_a_shelf_board_with_the_room_floor_far_below_is_support():
    # a compartment of world seed 30 whose board is too small in the image for a large plane: the room's floor,
    # 40 cm below it and parallel, kept it from being support, and the board came back as one big proposal
    frame, instance = synth_test_frame(30, 5, "shelf")
    ps = Segmenter(SegmenterConfig(time_budget_ms=30000)).process(frame)
    assert ps.status == "ok", ps.error
    pred = labels_from_proposals(ps)
    background = instance == 0
    assert max(((pred == p.index + 1) & background).sum() for p in ps.proposals) < 0.02 * pred.size


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")
def test_colour_kernels_match_numpy():
    """Histogram models, candidates and feet: the kernels give the numpy path's results (random cells)."""
    from services.segmenter.appearance import _candidates, _candidates_kernel, _feet, _feet_kernel, _models

    rng = np.random.default_rng(5)
    cfg = SegmenterConfig()
    seen = np.zeros(3, int)  # candidates, non-candidates, feet: the comparisons are not all-False
    for t in range(40):
        h, w, n_planes = int(rng.integers(5, 40)), int(rng.integers(5, 40)), int(rng.integers(1, 4))
        idx_ok = np.sort(rng.choice(h * w, int(rng.integers(h * w // 2, h * w)), replace=False))
        plane_id = rng.integers(-1, n_planes, len(idx_ok)).astype(np.int32)
        rows = np.flatnonzero(plane_id >= 0)
        gi, k = idx_ok[rows], plane_id[rows]
        rgb = rng.normal(100, 8 + 40 * (t % 3), (h * w, 3)).clip(0, 255).astype(np.float32)
        a, b = _models(rgb, gi, k, n_planes, True), _models(rgb, gi, k, n_planes, False)
        assert np.array_equal(a[0], b[0], equal_nan=True) and np.array_equal(a[1], b[1], equal_nan=True)
        med, sig = a
        cand = _candidates(rgb, gi, k, med, sig, cfg)
        f32 = np.float32
        fast = _candidates_kernel(rgb, gi, k, med, sig, f32(cfg.colour_relief_min), f32(cfg.colour_relief_sigmas),
                                  f32(45.0), np.empty(len(gi), bool))  # fmt: skip
        assert np.array_equal(cand, fast)
        seen[:2] += cand.sum(), (~cand).sum()
        cand |= rng.random(len(gi)) < 0.3
        p_ok = rng.normal(0, 0.05, (len(idx_ok), 3)).astype(np.float32)
        planes = [
            Plane(rng.normal(size=3) / np.sqrt(3), float(rng.normal(0, 0.01)), 100) for _ in range(n_planes)
        ]
        row_of = np.full(h * w, -1, np.int64)
        row_of[idx_ok] = np.arange(len(idx_ok))
        nrm = np.array([p.normal for p in planes], np.float32)
        off = np.array([p.offset for p in planes], np.float32)
        ref = _feet(cand, gi, k, p_ok, idx_ok, plane_id >= 0, planes, (h, w), cfg)
        got = _feet_kernel(cand, gi, k, p_ok, row_of, plane_id >= 0, nrm, off, f32(cfg.relief_tall_m), h, w,
                           np.empty(len(gi), bool))  # fmt: skip
        assert np.array_equal(ref, got)
        seen[2] += ref.sum()
    assert (seen > 0).all(), seen


@pytest.mark.parametrize("compiled", [True, False])
def test_trim_to_colour_under_dots_trims_every_mask_beside_a_removed_cell(compiled: bool):
    """Under a dot pattern every cluster's pixels of its plane's colour, within a cell of that plane's removed
    cells, go (a can's mask a cell past its outline), not only those of colour-relief clusters."""
    s, h, w = 4, 10, 10
    color = np.zeros((h * s, w * s, 3), np.uint8)
    color[:] = GREEN
    color[8:24, 8:22] = RED  # the object; its mask reaches two pixel columns of floor at 22-23
    lb = np.zeros((h, w), np.uint16)
    lb[2:6, 2:6] = 1
    removed = np.zeros((h, w), np.int32)  # the floor's cells, all but the object's
    removed[2:6, 2:6] = -1
    med = (np.array([[56, 110]]) / 236).astype(np.float32)
    tint = Tint(np.zeros((h, w), bool), np.full((h, w), -1, np.int32), med, np.full((1, 2), 1e-3, np.float32))
    labels = np.zeros((h * s, w * s), np.uint16)
    labels[8:24, 8:24] = 1
    cfg = SegmenterConfig(compiled=compiled)
    out = trim_to_colour(labels.copy(), color, lb, tint, s, cfg, removed)
    assert (out[8:24, 8:22] == 1).all() and (out[8:24, 22:24] == 0).all()
    assert (trim_to_colour(labels.copy(), color, lb, tint, s, cfg) == labels).all()  # no colour-relief cells


def _two_part_cluster(top: float, pattern: str) -> tuple[np.ndarray, np.ndarray, tuple, list[Plane]]:
    """A 12 x 20 cell cluster on a floor facing up (y = 0.5 m, camera frame): its left half red and its right
    half grey ('halves') or the two colours in a checker of 2-cell squares; the red part `top` m higher."""
    h, w = 16, 24
    lab = np.zeros((h, w), np.int32)
    lab[2:14, 2:22] = 1
    rgb = np.full((h, w, 3), 120, np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    red = (xx < 12) if pattern == "halves" else ((yy // 2 + xx // 2) % 2 == 0)
    rgb[red] = (200, 40, 40)
    x, z = (xx * 0.01).astype(np.float32), np.full((h, w), 1.0, np.float32)
    y = np.where(red, 0.5 - 0.02 - top, 0.5 - 0.02).astype(np.float32)
    return lab, rgb, (x, y, z), [Plane(np.array([0.0, -1.0, 0.0]), 0.5, 1000)]


@pytest.mark.parametrize("compiled", [True, False])
def test_two_colours_split_a_stack_not_a_two_tone_object_or_a_texture(compiled: bool):
    from services.segmenter.stacks import split_two_colours

    cfg = SegmenterConfig(compiled=compiled)
    lab, rgb, pts, planes = _two_part_cluster(0.05, "halves")  # a red box on a grey plate
    out, n = split_two_colours(lab, 2, rgb, cfg, pts, planes)
    assert n == 3 and (out[2:14, 2:12] == 1).all() and (out[2:14, 12:22] == 2).all()
    lab, rgb, pts, planes = _two_part_cluster(0.0, "halves")  # one object, two colours side by side
    assert split_two_colours(lab, 2, rgb, cfg, pts, planes)[1] == 2
    lab, rgb, pts, planes = _two_part_cluster(0.05, "checker")  # a texture: many pieces of each colour
    assert split_two_colours(lab, 2, rgb, cfg, pts, planes)[1] == 2
    lab, rgb, pts, planes = _two_part_cluster(0.05, "halves")
    off = cfg.model_copy(update={"two_colour_min": 0.0})
    assert split_two_colours(lab, 2, rgb, off, pts, planes)[1] == 2
