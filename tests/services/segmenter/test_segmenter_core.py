"""Segmenter core on hand-made scenes with exact ground truth (services/segmenter/testscenes.py)."""

from __future__ import annotations

import numpy as np
import pytest

from common.masks import rle_decode, rle_encode
from common.messages import CameraIntrinsics, Frame
from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals
from services.segmenter.proposals import _rle_from_crop
from services.segmenter.warmup import warm_up_frame
from synth.testscenes import Scene, Shape, render, tabletop_scene, touching_boxes

W, H = 640, 360


def best_ious(inst: np.ndarray, pred: np.ndarray) -> dict[int, float]:
    out = {}
    for g in np.unique(inst)[1:]:
        gm = inst == g
        best = 0.0
        for p in np.unique(pred[gm]):
            if p == 0:
                continue
            pm = pred == p
            best = max(best, (gm & pm).sum() / (gm | pm).sum())
        out[int(g)] = best
    return out


def purity(pred: np.ndarray, inst: np.ndarray) -> list[np.ndarray]:
    """Per proposal: the share of its pixels on each ground-truth object (background excluded)."""
    out = []
    for p in np.unique(pred)[1:]:
        c = np.bincount(inst[pred == p], minlength=inst.max() + 1)[1:].astype(float)
        out.append(c / max(c.sum(), 1))
    return out


@pytest.fixture(scope="module")
def boxes_scene():
    """Four well separated boxes on a table: every method should find exactly these."""
    shapes = [
        Shape("box", (-0.2, -0.15, 0.04), (0.10, 0.08, 0.08), (200, 50, 50), yaw_deg=10),
        Shape("box", (0.15, -0.12, 0.06), (0.08, 0.08, 0.12), (50, 180, 60), yaw_deg=35),
        Shape("box", (-0.1, 0.18, 0.05), (0.12, 0.10, 0.10), (40, 60, 200), yaw_deg=60),
        Shape("box", (0.2, 0.15, 0.03), (0.09, 0.14, 0.06), (220, 200, 40), yaw_deg=80),
    ]
    return render(Scene(shapes=shapes), width=W, height=H, noise_m=0.001, seed=1)


@pytest.fixture(scope="module")
def mixed_scene():
    """Boxes, cans and balls: curved objects the literal rule splits."""
    return render(tabletop_scene(6, seed=1), width=W, height=H, noise_m=0.001, seed=2)


@pytest.mark.parametrize("method", ["refined", "paper", "dbscan"])
def test_known_boxes_scene(boxes_scene, method):
    frame, inst = boxes_scene
    seg = Segmenter(SegmenterConfig(method=method, time_budget_ms=30000))
    pset = seg.process(frame)
    assert pset.status == "ok", pset.error
    pred = labels_from_proposals(pset)
    ious = best_ious(inst, pred)
    if method == "paper":
        # the literal rule separates a box's top from its sides (normals 90 degrees apart, shading differs)
        assert len(pset.proposals) >= 4
        assert all(p.max() > 0.95 for p in purity(pred, inst)), "a proposal mixes two boxes"
    else:
        assert len(pset.proposals) == 4
        assert min(ious.values()) > 0.8, ious


def test_refined_keeps_curved_objects_whole(mixed_scene):
    frame, inst = mixed_scene
    pset = Segmenter(SegmenterConfig()).process(frame)
    pred = labels_from_proposals(pset)
    ious = best_ious(inst, pred)
    assert len(pset.proposals) == inst.max()
    assert min(ious.values()) > 0.8, ious
    # the literal rule splits at least one curved object or box into parts
    paper = labels_from_proposals(Segmenter(SegmenterConfig(method="paper")).process(frame))
    assert min(best_ious(inst, paper).values()) < min(ious.values())


def test_masks_follow_boundaries_not_boxes(mixed_scene):
    frame, inst = mixed_scene
    pset = Segmenter(SegmenterConfig()).process(frame)
    pred = labels_from_proposals(pset)
    gt_kind = {i + 1: sh.kind for i, sh in enumerate(tabletop_scene(6, seed=1).shapes)}
    balls = 0
    for p in pset.proposals:
        m = pred == p.index + 1
        g = np.bincount(inst[m]).argmax()
        x0, y0, x1, y1 = p.box
        box_area = (x1 - x0) * (y1 - y0)
        box_mask = np.zeros_like(m)
        box_mask[y0:y1, x0:x1] = True
        gm = inst == g
        iou_mask = (gm & m).sum() / (gm | m).sum()
        iou_box = (gm & box_mask).sum() / (gm | box_mask).sum()
        assert iou_mask > iou_box, (p.index, iou_mask, iou_box)
        if gt_kind.get(int(g)) == "sphere":
            balls += 1
            assert m.sum() / box_area < 0.85  # a disc fills pi/4 of its box
    assert balls >= 1


@pytest.mark.parametrize("method", ["refined", "paper"])
def test_touching_objects_differing_in_colour_and_orientation_separate(method):
    frame, inst = render(touching_boxes((200, 40, 40), (20, 20, 90), roll_deg=40), width=W, height=H, seed=3)
    pset = Segmenter(SegmenterConfig(method=method)).process(frame)
    pred = labels_from_proposals(pset)
    assert pset.status == "ok"
    if method == "refined":
        assert len(pset.proposals) == 2
        assert min(best_ious(inst, pred).values()) > 0.8
    # no proposal holds a sizeable part of both boxes
    # (the literal rule can still bridge a little through blended crease normals, counted below 40%)
    limit = 0.02 if method == "refined" else 0.4
    assert all(np.sort(p)[-2] <= limit for p in purity(pred, inst)), purity(pred, inst)


@pytest.mark.parametrize("method", ["refined", "paper"])
def test_touching_objects_alike_in_both_cues_merge(method):
    frame, inst = render(touching_boxes((200, 40, 40), (200, 40, 40), roll_deg=0), width=W, height=H, seed=4)
    pset = Segmenter(SegmenterConfig(method=method)).process(frame)
    pred = labels_from_proposals(pset)
    # some proposal covers a good part of both boxes
    assert any(np.sort(p)[-2] > 0.3 for p in purity(pred, inst)), purity(pred, inst)


def test_paper_rule_merges_when_one_cue_agrees():
    """C = C_d AND (C_s OR C_c): coplanar touching boxes of different colour stay connected by shape."""
    frame, inst = render(touching_boxes((200, 40, 40), (20, 20, 90), roll_deg=0), width=W, height=H, seed=5)
    pred = labels_from_proposals(Segmenter(SegmenterConfig(method="paper")).process(frame))
    assert any(np.sort(p)[-2] > 0.3 for p in purity(pred, inst))
    # with the colour cut of the refined mode switched on, they separate
    cut = Segmenter(SegmenterConfig(colour_cut_threshold=20)).process(frame)
    assert all(np.sort(p)[-2] < 0.05 for p in purity(labels_from_proposals(cut), inst))


def test_planes_are_removed():
    frame, _ = render(Scene(shapes=[]), width=W, height=H, noise_m=0.001)
    pset = Segmenter(SegmenterConfig()).process(frame)
    assert pset.status == "empty" and pset.proposals == []
    assert "planes removed" in pset.error


def test_proposal_fields(boxes_scene):
    frame, inst = boxes_scene
    cfg = SegmenterConfig(crop_size=96, max_points_per_proposal=500)
    pset = Segmenter(cfg).process(frame)
    assert pset.image_size == (H, W)
    assert set(pset.timings_ms) >= {
        "validate",
        "cells",
        "normals",
        "planes",
        "cluster",
        "pixels",
        "proposals",
        "total",
    }
    for p in pset.proposals:
        assert p.proposal_id == f"{frame.camera_id}/{frame.video}/{frame.seq}/{p.index}"
        assert p.rgb_crop.shape == (96, 96, 3) and p.rgb_crop.dtype == np.uint8
        assert p.depth_crop.shape == (96, 96) and p.depth_crop.dtype == np.uint16
        assert p.points.dtype == np.float32 and p.points.shape[1] == 3 and len(p.points) <= 500
        m = rle_decode(p.mask)
        assert m.shape == (H, W)
        x0, y0, x1, y1 = p.box
        assert m[y0:y1, x0:x1].sum() == m.sum()  # box is tight
        assert m[y0, x0:x1].any() and m[y1 - 1, x0:x1].any()
        # crops: the masked object is centred and the background blacked out
        assert p.rgb_crop[0, 0].sum() == 0 and p.depth_crop[48, 48] > 0
        z = frame.depth[m] * frame.depth_scale
        assert abs(p.centroid[2] - z[z > 0].mean()) < 0.01
        assert 0.05 < max(p.extent) < 0.3
        assert p.num_points == int((m & (frame.depth > 0)).sum()) or p.num_points <= m.sum()


def test_rle_from_crop_matches_full_encoder():
    rng = np.random.default_rng(0)
    for _ in range(50):
        h, w = rng.integers(5, 40, 2)
        full = np.zeros((h, w), bool)
        y0, x0 = rng.integers(0, h), rng.integers(0, w)
        y1, x1 = rng.integers(y0 + 1, h + 1), rng.integers(x0 + 1, w + 1)
        crop = rng.random((y1 - y0, x1 - x0)) < 0.5
        full[y0:y1, x0:x1] = crop
        got = _rle_from_crop(crop, y0, x0, h, w)
        ref = rle_encode(full)
        assert np.array_equal(got.counts, ref.counts)
        assert np.array_equal(rle_decode(got), full)


# ------------------------------------------------------------------------------------------------ robustness


def _frame(color: np.ndarray, depth: np.ndarray, **intr) -> Frame:
    h, w = depth.shape[:2]
    k = dict(width=w, height=h, fx=0.6 * w, fy=0.6 * w, cx=w / 2, cy=h / 2) | intr
    # unchecked (the contract refuses most of these frames at the bus, tests/common/test_limits.py): the core
    # must still cope with whatever a caller in the same process hands it
    intrinsics = CameraIntrinsics.model_construct(**k)
    return Frame.model_construct(camera_id="t", seq=1, intrinsics=intrinsics, color=color, depth=depth)


def test_all_zero_depth_is_empty():
    pset = Segmenter().process(_frame(np.zeros((120, 160, 3), np.uint8), np.zeros((120, 160), np.uint16)))
    assert pset.status == "empty" and "no valid" in pset.error


def test_nan_depth_is_handled(boxes_scene):
    frame, _ = boxes_scene
    d = frame.depth.astype(np.float32)
    d[::7, ::5] = np.nan
    d[100:120, 100:200] = np.inf
    f2 = frame.model_copy(update={"depth": d})
    pset = Segmenter().process(f2)
    assert pset.status == "ok" and len(pset.proposals) == 4
    all_nan = frame.model_copy(update={"depth": np.full(frame.depth.shape, np.nan, np.float32)})
    assert Segmenter().process(all_nan).status == "empty"


def test_mismatched_sizes_are_an_error():
    pset = Segmenter().process(_frame(np.zeros((100, 160, 3), np.uint8), np.ones((120, 160), np.uint16)))
    assert pset.status == "error" and "depth" in pset.error and "160x100" in pset.error


@pytest.mark.parametrize(
    "intr, field",
    [
        ({"fx": 1e-3}, "fx"),
        ({"fy": 1e7}, "fy"),
        ({"cx": 1e6}, "principal point"),
        ({"width": 999}, "intrinsics"),
    ],
)
def test_absurd_intrinsics_are_an_error(intr, field):
    pset = Segmenter().process(
        _frame(np.zeros((120, 160, 3), np.uint8), np.full((120, 160), 800, np.uint16), **intr)
    )
    assert pset.status == "error" and field in pset.error, pset.error


def test_bad_arrays_are_an_error():
    f = _frame(np.zeros((120, 160), np.uint8), np.ones((120, 160), np.uint16))
    assert "color" in Segmenter().process(f).error
    f = _frame(np.zeros((120, 160, 3), np.uint8), np.ones((120, 160, 2), np.uint16))
    assert Segmenter().process(f).status == "error"


def test_a_frame_that_is_all_one_plane():
    depth = np.full((270, 480), 900, np.uint16)  # a wall facing the camera
    pset = Segmenter().process(_frame(np.full((270, 480, 3), 128, np.uint8), depth))
    assert pset.status == "empty"


def test_300_objects_bounded():
    # a table seen from above at 1 m with 20 x 15 blocks standing on it (depth drawn directly: fast)
    rng = np.random.default_rng(7)
    depth = np.full((540, 960), 1000, np.uint16)
    color = np.full((540, 960, 3), 120, np.uint8)
    for i in range(20):
        for j in range(15):
            y, x = 30 + j * 32, 160 + i * 32
            depth[y : y + 24, x : x + 24] = 1000 - rng.integers(30, 90)
            color[y : y + 24, x : x + 24] = rng.integers(0, 255, 3)
    frame = _frame(color, depth)
    cfg = SegmenterConfig(max_proposals=100, min_cluster_points=30, time_budget_ms=20000)
    pset = Segmenter(cfg).process(frame)
    assert pset.status == "ok", pset.error
    assert len(pset.proposals) == 100 and "max_proposals" in pset.error
    full = Segmenter(
        SegmenterConfig(max_proposals=1000, min_cluster_points=30, time_budget_ms=20000)
    ).process(frame)
    assert len(full.proposals) == 300
    tight = Segmenter(SegmenterConfig(time_budget_ms=1))
    out = tight.process(frame)
    assert out.status == "timeout" and out.proposals == [] and tight.counters["timeout"] == 1
    assert tight.counters["retried"] == 1  # tried once more before it counts as a timeout


def test_a_timeout_is_tried_again_and_counted_once():
    class StallsOnce(
        Segmenter
    ):  # the first attempt stalls (a kernel compiled on first use), the next does not
        stalls = 1

        def _attempt(self, frame, budget_ms=None):
            if self.stalls:
                self.stalls -= 1
                pset = super()._attempt(frame, budget_ms)
                pset.status, pset.proposals = "timeout", []
                return pset
            return super()._attempt(frame, budget_ms)

    frame = warm_up_frame()
    seg = StallsOnce(SegmenterConfig(time_budget_ms=1e6), warm_up=False)
    out = seg.process(frame)
    assert out.status == "ok" and len(out.proposals) == 2
    assert seg.counters == {"frames": 1, "ok": 1, "empty": 0, "error": 0, "timeout": 0, "retried": 1}
    never = StallsOnce(SegmenterConfig(time_budget_ms=1e6, timeout_retries=0), warm_up=False)
    assert never.process(frame).status == "timeout" and never.counters["timeout"] == 1


def test_the_start_up_frame_reaches_every_stage_and_is_not_counted():
    seg = Segmenter(SegmenterConfig())
    assert seg.counters == {"frames": 0, "ok": 0, "empty": 0, "error": 0, "timeout": 0, "retried": 0}
    out = Segmenter(SegmenterConfig(time_budget_ms=1e6), warm_up=False).process(warm_up_frame())
    # the box and the 8 mm flat object (the relief stage's case): the planes and proposal stages both ran
    assert out.status == "ok" and len(out.proposals) == 2, out.error
    assert {"cells", "planes", "cluster", "pixels", "proposals"} <= set(out.timings_ms)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="min_depth_m"):
        SegmenterConfig(min_depth_m=3, max_depth_m=2)
    with pytest.raises(ValueError, match="method"):
        SegmenterConfig(method="kmeans")


@pytest.mark.parametrize("method", ["refined", "paper"])
def test_compiled_edge_kernel_matches_numpy(mixed_scene, method):
    from services.segmenter import conditional as C

    if not C.HAVE_NUMBA:
        pytest.skip("numba not installed")
    frame, _ = mixed_scene
    out = {}
    for compiled in (False, True):
        cfg = SegmenterConfig(method=method, compiled=compiled, colour_cut_threshold=25)
        out[compiled] = Segmenter(cfg).process(frame)
    a, b = (labels_from_proposals(out[c]) for c in (False, True))
    assert len(out[False].proposals) == len(out[True].proposals) > 0
    assert (a == b).mean() > 0.999


def test_connectability_rules_and_their_named_thresholds():
    import itertools

    from services.segmenter import connect
    from services.segmenter.conditional import method_for

    for c_d, c_s, c_c in itertools.product([False, True], repeat=3):
        got = connect.paper_rule(np.array([c_d]), np.array([c_s]), np.array([c_c]))
        assert bool(got[0]) == (c_d and (c_s or c_c)), (c_d, c_s, c_c)
    for cues in itertools.product([False, True], repeat=4):
        got = connect.refined_rule(*(np.array([c]) for c in cues))
        assert bool(got[0]) == (cues[0] and any(cues[1:])), cues
    cfg = SegmenterConfig()
    assert (
        (cfg.distance_threshold_m, cfg.normal_angle_deg, cfg.intensity_threshold)
        == (
            connect.SIGMA_D_M,
            connect.SIGMA_S_DEG,
            connect.SIGMA_C,
        )
        == (0.02, 10.0, 8.0)
    )
    assert method_for(SegmenterConfig.paper()).name == "paper" and method_for(cfg).name == "refined"
    with pytest.raises(ValueError, match="method"):
        method_for(SegmenterConfig(method="dbscan"))
