"""The bootstrap interval over test objects (evaluation/bootstrap.py) on cases small enough to work out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from common.categories import CATEGORIES
from common.metrics import SemanticAccumulator
from evaluation.bootstrap import (
    UnitCounts,
    bootstrap_ci,
    bootstrap_means,
    group_units,
    mean_scores,
)


def counts(*rows: tuple[float, float, float]) -> np.ndarray:
    """One unit per row, a single category: (tp, num_pred, num_gt)."""
    return np.asarray(rows, np.float64).reshape(len(rows), 1, 3)


def test_mean_scores_by_hand() -> None:
    # category 1: tp 1 of 2 predictions and 4 objects -> P 1/2, R 1/4, F 2*(1/8)/(3/4) = 1/3
    # category 2: nothing predicted, 2 objects -> P 1, R 0, F 0;  category 3: absent -> not averaged
    c = np.array([[1, 2, 4], [0, 0, 2], [0, 0, 0]], np.float64)
    m = mean_scores(c)
    assert m["precision"] == pytest.approx((0.5 + 1.0) / 2)
    assert m["recall"] == pytest.approx((0.25 + 0.0) / 2)
    assert m["f"] == pytest.approx((1 / 3 + 0.0) / 2)


def test_interval_of_two_objects_by_hand() -> None:
    # object a: found (tp 1, pred 1, gt 1); object b: predicted as this class but missed (tp 0, pred 1, gt 1).
    # Resamples of two units: {a, a} F = 1 (prob 1/4), {a, b} F = 1/2 (prob 1/2), {b, b} F = 0 (prob 1/4).
    c = counts((1, 1, 1), (0, 1, 1))
    assert mean_scores(c.sum(0))["f"] == pytest.approx(0.5)
    reps = bootstrap_means(c, n_boot=4000, seed=1)["f"]
    assert set(np.round(reps, 6)) == {0.0, 0.5, 1.0}
    assert np.mean(reps == 0.5) == pytest.approx(0.5, abs=0.03)
    assert bootstrap_ci(c, n_boot=4000, seed=1)["f"] == [0.0, 1.0]  # 2.5% and 97.5% quantiles
    assert bootstrap_ci(c, n_boot=4000, level=0.4, seed=1)["f"] == [0.5, 0.5]  # 30% and 70% quantiles


def test_identical_objects_give_a_point_interval() -> None:
    c = counts(*[(1, 2, 1)] * 5)  # every object: P 1/2, R 1 -> F 2/3 whatever the resample
    lo, hi = bootstrap_ci(c, n_boot=200)["f"]
    assert lo == pytest.approx(2 / 3) and hi == pytest.approx(2 / 3)


def test_interval_contains_the_estimate_and_narrows_with_more_objects() -> None:
    rng = np.random.default_rng(0)

    def sample(n: int) -> np.ndarray:
        hit = rng.random(n) < 0.6
        return counts(*[(float(h), 1.0, 1.0) for h in hit])

    small, large = sample(20), sample(500)
    for c in (small, large):
        lo, hi = bootstrap_ci(c)["f"]
        assert lo <= mean_scores(c.sum(0))["f"] <= hi
    width = lambda c: np.diff(bootstrap_ci(c)["f"])[0]  # noqa: E731
    assert width(large) < width(small)


def test_clusters_sum_their_units() -> None:
    c = counts((1, 1, 1), (0, 1, 1), (1, 1, 2))
    g = group_units(c, ["x", "y", "x"])
    assert g.shape == (2, 1, 3)
    np.testing.assert_array_equal(g[0, 0], [2, 2, 3])
    np.testing.assert_array_equal(g[1, 0], [0, 1, 1])
    with pytest.raises(ValueError, match="clusters"):
        group_units(c, ["x"])


def test_unit_counts_add_up_to_the_paper_counts() -> None:
    """One 12x12 frame, 2 categories: object 1 (category 1) found as 1, object 2 (category 2) taken for 1,
    and a prediction of category 2 on the background. Unit sums must equal SemanticAccumulator's counts."""
    gi = np.zeros((12, 12), np.int32)
    gc = np.zeros((12, 12), np.uint8)
    gi[0:4, 0:4], gc[0:4, 0:4] = 1, 1
    gi[6:10, 6:10], gc[6:10, 6:10] = 2, 2
    pi = np.zeros_like(gi)
    pc = np.zeros_like(gc)
    pi[0:4, 0:4], pc[0:4, 0:4] = 5, 1  # exact match, right class
    pi[6:10, 6:9], pc[6:10, 6:9] = 6, 1  # IoU 12/16, wrong class
    pi[11, 0:3], pc[11, 0:3] = 7, 2  # background
    classes = {5: 1, 6: 1, 7: 2}
    acc = SemanticAccumulator(2)
    acc.add(gi, gc, pc, pi, classes)
    u = UnitCounts(2)
    u.add_frame("v", 0, gi, gc, pi, pc, classes, {1: "cat1-000", 2: "cat2-000"})
    inst, pix = u.instance, u.pixel
    for c in (1, 2):
        ref_i, ref_p = acc.instance[c], acc.pixel[c]
        assert list(inst.sum(0)[c - 1]) == [ref_i.tp, ref_i.num_pred, ref_i.num_gt]
        assert list(pix.sum(0)[c - 1]) == [ref_p.tp, ref_p.num_pred, ref_p.num_gt]
    # by hand: the background unit holds the stray category-2 prediction; object 2 holds its miss
    keys = u.keys
    bg, o1, o2 = keys.index("v/0/background"), keys.index("v/1"), keys.index("v/2")
    np.testing.assert_array_equal(inst[o1], [[1, 1, 1], [0, 0, 0]])
    np.testing.assert_array_equal(inst[o2], [[0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(inst[bg], [[0, 0, 0], [0, 1, 0]])
    assert u.objects == 2
    assert u.clusters["instance"][o2] == "cat2-000"


def test_frame_geometry_scores_as_painting_the_masks() -> None:
    """The once-per-frame geometry (cells of proposal cover) gives exactly the counts of painting the masks,
    for overlapping proposals and any order of confidences, classes and unclassified proposals."""
    from common.dataset import Intrinsics, VideoFrame
    from common.gtprops import gt_proposal_set
    from common.masks import rle_encode
    from common.metrics import paint
    from evaluation.bootstrap import FrameGeometry

    rng = np.random.default_rng(3)
    h, w, C = 40, 60, 3
    gi = np.zeros((h, w), np.uint16)
    gc = np.zeros((h, w), np.uint8)
    for n, (y, x, c) in enumerate([(2, 2, 1), (5, 25, 2), (22, 8, 3), (20, 40, 1)], start=1):
        gi[y : y + 14, x : x + 14], gc[y : y + 14, x : x + 14] = n, c
    fr = VideoFrame(0, np.zeros((h, w, 3), np.uint8), np.full((h, w), 800, np.uint16), None, gi, gc)
    pset, _ = gt_proposal_set(fr, Intrinsics(w, h, 50.0, 50.0, w / 2, h / 2), crop_size=16, video="v")
    props = []
    for p in pset.proposals:  # grow or shift each mask so that proposals overlap and miss objects
        m = np.zeros((h, w), bool)
        x0, y0, x1, y1 = p.box
        dy, dx = rng.integers(-4, 5, 2)
        m[max(0, y0 + dy) : y1 + dy + 3, max(0, x0 + dx) : x1 + dx + 3] = True
        props.append(p.model_copy(update={"mask": rle_encode(m)}))
    extra = np.zeros((h, w), bool)
    extra[30:38, 50:58] = True  # on the background
    props.append(props[0].model_copy(update={"mask": rle_encode(extra), "index": len(props)}))
    pset = pset.model_copy(update={"proposals": props})
    geom = FrameGeometry.build(pset, gi, gc, C)
    names = list(CATEGORIES[:C])  # paint() maps names to common.categories ids: 1, 2, 3
    for trial in range(20):
        classes = {p.index: names[rng.integers(C)] for p in props if rng.random() < 0.85}
        scores = {p.index: float(rng.choice([0.2, 0.5, 0.9])) for p in props}
        ids = {i: names.index(n) + 1 for i, n in classes.items()}
        ref = UnitCounts(C)
        cat, inst, pcls = paint(pset, classes, scores)
        ref.add_frame("v", 0, gi, gc, inst, cat, pcls)
        fast = UnitCounts(C)
        fast.add_painted(geom, ids, scores)
        assert fast.keys == ref.keys, trial
        np.testing.assert_array_equal(fast.instance, ref.instance, err_msg=str(trial))
        np.testing.assert_array_equal(fast.pixel, ref.pixel, err_msg=str(trial))
