"""The offline propagation replay's scoring: precision and labelled share over the unlabelled proposals."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.propagation import ReplayData, replay_rules, score


def _data(truth, manual, video=None, world=None, captures=None) -> ReplayData:
    n = len(truth)
    return ReplayData(
        ids=np.array([f"p{i}" for i in range(n)]),
        rows=np.arange(n),
        video=np.array(video or ["v"] * n),
        frame=np.arange(n),
        centroid=np.zeros((n, 3)),
        world=np.zeros((n, 3)) if world is None else np.asarray(world, float),
        extent=np.zeros((n, 3)),
        truth=np.asarray(truth),
        instance=np.zeros(n, np.int64),
        iou=np.zeros(n, np.float32),
        manual=np.asarray(manual),
        X=np.zeros((n, 2), np.float32),
        block_dims=(1, 1),
        feature_model="m",
        captures=captures or {},
        classes=["a", "b"],
    )


def test_score_counts_background_as_wrong_and_skips_manual_labels():
    d = _data(truth=[0, 1, -1, 0, 1], manual=[0, -1, -1, -1, -1])
    s = score(d, np.array([0, 1, 0, -1, 0]))  # row 0 is a person's label: not scored
    assert s["n_unlabelled"] == 4 and s["n_labelled"] == 3 and s["n_correct"] == 1
    assert s["precision"] == pytest.approx(1 / 3) and s["labelled_share"] == pytest.approx(3 / 4)
    assert s["n_background_labelled"] == 1
    assert s["per_category"] == {"a": {"n": 2, "correct": 0}, "b": {"n": 1, "correct": 1}}
    assert score(d, np.full(5, -1))["precision"] is None


def test_replay_rules_scores_every_variant_both_ways():
    # one object seen in three frames (same world point), a person labelled the first view; video "v" was
    # recorded with category a (controlled capture)
    d = _data(
        truth=[0, 0, 0, 1], manual=[0, -1, -1, -1], world=[[0, 0, 0]] * 3 + [[1, 1, 1]], captures={"v": 0}
    )
    P = np.array([[0.9, 0.1], [0.4, 0.6], [0.5, 0.5], [0.2, 0.8]], np.float32)
    rows = {(r["variant"], r["controlled"]): r for r in replay_rules(d, P)}
    assert len(rows) == 8
    # binary rule per proposal: only row 3 passes (b at 0.8); the capture rules b out of video v
    assert rows[("ovr", False)]["n_labelled"] == 1 and rows[("ovr", False)]["precision"] == 1.0
    assert rows[("ovr", True)]["n_labelled"] == 0
    # tracks: the person's label carries to both other views; row 3, exclusive q_b = 4 / (1 + 4 + 1/4) = 0.76
    assert rows[("exclusive+tracks", False)]["n_correct"] == 3
    assert rows[("exclusive+tracks", True)]["n_labelled"] == 2  # b ruled out: the object's two views only
    assert rows[("ovr+tracks", False)]["n_labelled"] == 3 and rows[("ovr+tracks", False)]["precision"] == 1.0


def test_replay_refit_seeds_from_the_first_fit_and_scores_the_second():
    from evaluation.propagation import replay_refit

    # two objects of three views each (tracks by world point) and one lone view; a person labelled one view of
    # each object: their tracks are anchored, so one other view of each is a seed (at 1.0); the lone view is
    # a sure a (0.97): the third seed
    rng = np.random.default_rng(0)
    d = _data(
        truth=[0, 0, 0, 1, 1, 1, 0],
        manual=[0, -1, -1, 1, -1, -1, -1],
        world=[[0, 0, 0]] * 3 + [[1, 1, 1]] * 3 + [[2, 2, 2]],
    )
    d.X = np.concatenate([rng.normal(0, 0.1, (3, 2)), rng.normal(3, 0.1, (3, 2)), rng.normal(0, 0.1, (1, 2))])
    d.X = d.X.astype(np.float32)
    P = np.array([[0.9, 0.1]] * 3 + [[0.1, 0.9]] * 3 + [[0.97, 0.01]], np.float32)
    (row,) = replay_refit(d, P, rounds=1)
    assert row["variant"] == "refit 1" and row["seeds"] == 3 and not row["controlled"]
    assert row["n_unlabelled"] == 5 and 0 <= row["n_labelled"] <= 5
