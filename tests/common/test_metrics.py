"""common.metrics: the paper's instance/pixel P/R/F, UOIS overlap/boundary P/R/F, and per-category versions."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from common.metrics import (
    PRF,
    CategorySegmentationAccumulator,
    SegmentationAccumulator,
    SemanticAccumulator,
    boundary_radius,
    category_segmentation_counts,
    disk,
    instance_categories,
    instance_prf,
    instances_from_semantic,
    match_instances,
    pixel_prf,
    seg2bmap,
    semantic_pixel_counts,
    uois_metrics,
)


def rects(shape, boxes) -> np.ndarray:
    out = np.zeros(shape, np.int32)
    for k, (y0, x0, y1, x1) in enumerate(boxes, start=1):
        out[y0:y1, x0:x1] = k
    return out


def naive_uois(gt: np.ndarray, pred: np.ndarray) -> dict:
    """A direct, slow reading of the UOIS definition: every pair on full images, brute-force best matching."""
    gids = [g for g in np.unique(gt) if g != 0]
    pids = [p for p in np.unique(pred) if p != 0]
    if not gids and not pids:
        return {"overlap_f": 1.0, "boundary_f": 1.0, "overlap_precision": 1.0, "overlap_recall": 1.0}
    if not pids:
        return {"overlap_f": 0.0, "boundary_f": 0.0, "overlap_precision": 1.0, "overlap_recall": 0.0}
    if not gids:
        return {"overlap_f": 0.0, "boundary_f": 0.0, "overlap_precision": 0.0, "overlap_recall": 1.0}
    r = int(np.ceil(0.003 * np.hypot(*gt.shape)))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    se = (xx * xx + yy * yy <= r * r).astype(np.uint8)
    F = np.zeros((len(gids), len(pids)))
    TP = np.zeros_like(F)
    BP = np.zeros_like(F)
    BR = np.zeros_like(F)
    for i, g in enumerate(gids):
        for j, p in enumerate(pids):
            gm, pm = gt == g, pred == p
            tp = (gm & pm).sum()
            TP[i, j] = tp
            pr, rc = tp / pm.sum(), tp / gm.sum()
            F[i, j] = 0 if tp == 0 else 2 * pr * rc / (pr + rc)
            gb, pb = seg2bmap(gm), seg2bmap(pm)
            BP[i, j] = (pb & cv2.dilate(gb.astype(np.uint8), se).astype(bool)).sum()
            BR[i, j] = (gb & cv2.dilate(pb.astype(np.uint8), se).astype(bool)).sum()
    best, best_pairs = -1.0, None
    k = min(len(gids), len(pids))
    for rows in itertools.permutations(range(len(gids)), k):
        for cols in itertools.permutations(range(len(pids)), k):
            tot = F[list(rows), list(cols)].sum()
            if tot > best + 1e-12:
                best, best_pairs = tot, list(zip(rows, cols, strict=False))
    idx = tuple(np.array(best_pairs).T)
    p = TP[idx].sum() / (pred > 0).sum()
    rr = TP[idx].sum() / (gt > 0).sum()
    bpd = sum(seg2bmap(pred == q).sum() for q in pids)
    brd = sum(seg2bmap(gt == g).sum() for g in gids)
    bp, br = BP[idx].sum() / bpd, BR[idx].sum() / brd
    f = lambda a, b: 0.0 if a + b == 0 else 2 * a * b / (a + b)  # noqa: E731
    return {"overlap_f": f(p, rr), "boundary_f": f(bp, br), "overlap_precision": p, "overlap_recall": rr}


def test_perfect_prediction_scores_one():
    gt = rects((60, 80), [(5, 5, 20, 30), (30, 40, 55, 70)])
    pred = gt * 7  # ids need not match
    assert instance_prf(gt, pred).f == 1.0
    assert pixel_prf(gt, pred).f == 1.0
    u = uois_metrics(gt, pred)
    assert u["overlap_f"] == pytest.approx(1.0) and u["boundary_f"] == pytest.approx(1.0)
    assert u["confident_share"] == 1.0


def test_instance_iou_threshold():
    gt = rects((40, 100), [(0, 0, 10, 10)])  # area 100
    good = rects((40, 100), [(0, 0, 10, 14)])  # IoU 100/140 = 0.71
    bad = rects((40, 100), [(0, 0, 10, 22)])  # IoU 100/220 = 0.45
    assert instance_prf(gt, good).tp == 1
    assert instance_prf(gt, bad).tp == 0
    assert instance_prf(gt, bad).precision == 0 and instance_prf(gt, bad).recall == 0
    # split in two halves: IoU exactly 0.5 is not above the threshold
    two = np.zeros_like(gt)
    two[0:10, 0:5] = 1
    two[0:10, 5:10] = 2
    assert instance_prf(gt, two).tp == 0
    two[0:10, 5] = 1  # 60 / 100
    assert instance_prf(gt, two).tp == 1
    m = match_instances(gt, good)
    assert m == [(1, 1, pytest.approx(100 / 140))]


def test_pixel_prf_counts():
    gt = rects((10, 10), [(0, 0, 5, 5)])
    pred = rects((10, 10), [(0, 0, 5, 10)])
    p = pixel_prf(gt, pred)
    assert (p.tp, p.num_pred, p.num_gt) == (25, 50, 25)
    assert p.precision == 0.5 and p.recall == 1.0 and p.f == pytest.approx(2 / 3)


@pytest.mark.parametrize(
    "gt_boxes, pred_boxes, expect",
    [
        ([(0, 0, 5, 5)], [], (1.0, 0.0, 0.0)),  # no prediction but objects
        ([], [(0, 0, 5, 5)], (0.0, 1.0, 0.0)),  # predictions but no objects
        ([], [], (1.0, 1.0, 1.0)),  # neither
    ],
)
def test_empty_cases(gt_boxes, pred_boxes, expect):
    gt, pred = rects((20, 20), gt_boxes), rects((20, 20), pred_boxes)
    u = uois_metrics(gt, pred)
    assert (u["overlap_precision"], u["overlap_recall"], u["overlap_f"]) == expect
    assert (u["boundary_precision"], u["boundary_recall"], u["boundary_f"]) == expect
    for prf in (instance_prf(gt, pred), pixel_prf(gt, pred)):
        assert (prf.precision, prf.recall, prf.f) == expect


def test_seg2bmap_and_disk():
    m = np.zeros((6, 6), bool)
    m[1:4, 1:4] = True
    b = seg2bmap(m)
    # a pixel is boundary when it differs from its right, lower or lower-right neighbour
    expect = np.zeros((6, 6), bool)
    expect[0, 0:4] = True  # differ from lower-right / lower neighbours
    expect[0:4, 0] = True
    expect[1:4, 3] = True
    expect[3, 1:4] = True
    assert np.array_equal(b, expect)
    assert disk(1).tolist() == [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    assert boundary_radius((480, 640)) == 3


def test_uois_matches_a_naive_implementation():
    rng = np.random.default_rng(0)
    for trial in range(12):
        shape = (48, 64)
        gt = np.zeros(shape, np.int32)
        pred = np.zeros(shape, np.int32)
        for k in range(1, rng.integers(1, 4) + 1):
            y, x = rng.integers(0, 36), rng.integers(0, 50)
            gt[y : y + rng.integers(5, 14), x : x + rng.integers(5, 16)] = k
        for k in range(1, rng.integers(0, 4) + 1):
            y, x = rng.integers(0, 36), rng.integers(0, 50)
            pred[y : y + rng.integers(4, 15), x : x + rng.integers(4, 16)] = 10 + k
        got, ref = uois_metrics(gt, pred), naive_uois(gt, pred)
        for key in ref:
            assert got[key] == pytest.approx(ref[key], abs=1e-9), (trial, key, got, ref)


def test_uois_confident_share_and_boundary_tolerance():
    gt = rects((100, 100), [(10, 10, 50, 50)])
    shifted = rects((100, 100), [(10, 11, 50, 51)])  # off by one pixel: boundary within 1 px
    u = uois_metrics(gt, shifted)
    assert u["boundary_f"] == pytest.approx(1.0)
    assert 0.9 < u["overlap_f"] < 1.0 and u["confident_share"] == 1.0
    far = rects((100, 100), [(10, 10, 50, 30)])  # half the object: F = 2/3 < 0.75
    assert uois_metrics(gt, far)["confident_share"] == 0.0


def test_accumulator_sums_counts_and_averages_uois():
    acc = SegmentationAccumulator()
    gt = rects((30, 30), [(0, 0, 10, 10), (15, 15, 25, 25)])
    acc.add(gt, gt)
    acc.add(gt, np.zeros_like(gt))
    s = acc.summary()
    assert s["frames"] == 2
    assert s["instance"]["tp"] == 2 and s["instance"]["num_gt"] == 4 and s["instance"]["recall"] == 0.5
    assert s["uois"]["overlap_f"] == pytest.approx(0.5)
    assert s["uois"]["overlap_precision"] == pytest.approx(1.0)


def test_prf_addition_and_dict():
    p = PRF(1, 2, 4)
    p += PRF(1, 2, 0)
    assert p.as_dict()["precision"] == 0.5 and p.recall == 0.5


def test_semantic_per_category():
    gt_inst = rects((40, 60), [(0, 0, 10, 10), (20, 20, 30, 30), (0, 40, 10, 50)])
    gt_cat = np.zeros_like(gt_inst)
    gt_cat[gt_inst == 1] = 2
    gt_cat[gt_inst == 2] = 2
    gt_cat[gt_inst == 3] = 5
    assert instance_categories(gt_inst, gt_cat) == {1: 2, 2: 2, 3: 5}
    pred_cat = gt_cat.copy()
    pred_cat[gt_inst == 2] = 5  # object 2 recognised as the wrong class
    acc = SemanticAccumulator(num_classes=5, class_names=["a", "b", "c", "d", "e"])
    acc.add(gt_inst, gt_cat, pred_cat)
    s = acc.summary()["per_category"]
    assert (
        s["b"]["instance"]["tp"] == 1
        and s["b"]["instance"]["num_gt"] == 2
        and s["b"]["instance"]["num_pred"] == 1
    )
    assert s["e"]["instance"]["tp"] == 1 and s["e"]["instance"]["num_pred"] == 2
    assert s["b"]["pixel"]["recall"] == 0.5 and s["b"]["pixel"]["precision"] == 1.0
    assert s["e"]["pixel"]["precision"] == 0.5
    assert s["a"]["instance"]["f"] == 1.0  # absent everywhere: nothing wrong
    px = semantic_pixel_counts(gt_cat, pred_cat, 5)
    assert px[2].tp == 100 and px[5].num_pred == 200
    # with explicit predicted instances and their classes
    acc2 = SemanticAccumulator(num_classes=5)
    acc2.add(gt_inst, gt_cat, pred_cat, pred_inst=gt_inst, pred_classes={1: 2, 2: 5, 3: 5})
    assert acc2.summary()["total"]["instance"]["tp"] == 2


def test_instances_from_semantic_splits_regions():
    cat = np.zeros((10, 20), np.uint8)
    cat[0:3, 0:3] = 1
    cat[5:8, 5:8] = 1
    cat[0:3, 10:13] = 4
    inst, classes = instances_from_semantic(cat)
    assert len(classes) == 3 and sorted(classes.values()) == [1, 1, 4]
    assert len(np.unique(inst)) == 4


def test_bad_inputs_are_clear():
    with pytest.raises(ValueError, match="shape"):
        uois_metrics(np.zeros((3, 3), int), np.zeros((3, 4), int))
    with pytest.raises(ValueError, match="integer"):
        instance_prf(np.zeros((3, 3), float), np.zeros((3, 3), float))
    with pytest.raises(ValueError, match="num_classes"):
        SemanticAccumulator(num_classes=0)


def per_category_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Five objects of three categories, each lost (or found) a different way, and a background proposal."""
    gt = rects(
        (60, 100), [(0, 0, 10, 10), (0, 20, 10, 30), (20, 0, 30, 20), (40, 0, 50, 10), (40, 10, 50, 20)]
    )
    cat = np.zeros_like(gt)
    for g, c in {1: 3, 2: 3, 3: 4, 4: 5, 5: 5}.items():  # chains, chains, cloth, gloves, gloves
        cat[gt == g] = c
    pred = np.zeros_like(gt)
    pred[0:10, 0:10] = 1  # object 1 found exactly
    pred[0:10, 20:22] = 2  # object 2: only a fifth covered -> missed
    pred[20:30, 0:7] = 3  # object 3 in three pieces -> split
    pred[20:30, 7:14] = 4
    pred[20:30, 14:20] = 7
    pred[40:50, 0:20] = 5  # objects 4 and 5 in one proposal -> merged
    pred[55:60, 50:60] = 6  # on the background: no category's
    return gt, cat, pred


def test_category_counts_say_how_each_object_was_lost():
    gt, cat, pred = per_category_scene()
    out = category_segmentation_counts(gt, cat, pred)
    assert set(out) == {3, 4, 5}
    chains, cloth, gloves = out[3], out[4], out[5]
    assert (chains["num_gt"], chains["found"], chains["num_pred"]) == (2, 1, 2)
    assert (chains["missed"], chains["split"], chains["merged"]) == (1, 0, 0)
    assert chains["gt_px"] == 200 and chains["pred_px"] == 120 and chains["tp_px"] == 120
    assert chains["confident"] == 1
    assert (cloth["found"], cloth["num_pred"], cloth["split"], cloth["missed"]) == (0, 3, 1, 0)
    assert cloth["tp_px"] == 70  # the pair-F matching keeps one piece
    assert (gloves["num_gt"], gloves["found"], gloves["num_pred"], gloves["merged"]) == (2, 0, 1, 2)


def test_category_accumulator_sums_frames_and_names_categories():
    gt, cat, pred = per_category_scene()
    acc = CategorySegmentationAccumulator(("bottles", "cans", "chains", "cloth", "gloves"))
    acc.add(gt, cat, pred)
    acc.add(gt, cat, gt)  # a perfect frame
    s = acc.summary()
    assert list(s) == ["chains", "cloth", "gloves"]
    ch = s["chains"]
    assert ch["objects"] == 4 and ch["instance"]["recall"] == pytest.approx(3 / 4)
    assert ch["instance"]["precision"] == pytest.approx(3 / 4)
    assert ch["overlap"]["recall"] == pytest.approx(320 / 400) and ch["overlap"]["precision"] == 1.0
    assert ch["confident_share"] == pytest.approx(3 / 4)
    assert s["gloves"]["lost"] == {"missed": 0, "split": 0, "merged": 2}
    other = CategorySegmentationAccumulator(acc.class_names)
    other.merge(acc)
    assert other.summary() == s


def test_category_overlap_precision_never_exceeds_one():
    """A proposal the pair-F matching gives to a small object it overlaps less than a large one counts its
    pixels for the small object's category (else that category's overlap precision could pass 1)."""
    gt = np.zeros((40, 40), np.int32)
    gt[0:4, 0:4] = 1  # a small chain
    gt[0:30, 10:40] = 2  # a large cloth
    cat = np.where(gt == 1, 3, np.where(gt == 2, 4, 0))
    pred = np.zeros_like(gt)
    pred[0:4, 0:20] = 1  # covers the chain and more of the cloth than of the chain
    pred[4:30, 10:40] = 2
    out = category_segmentation_counts(gt, cat, pred)
    for d in out.values():
        assert d["tp_px"] <= d["pred_px"]
    assert out[3]["tp_px"] == 16 and out[3]["pred_px"] == 80 and out[3]["num_pred"] == 0
