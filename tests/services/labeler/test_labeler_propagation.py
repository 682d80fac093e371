"""Propagation decisions at tau, the multi-class rule, the report, and the linear SVM baseline."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.labeler.baseline import LinearSVMBaseline
from services.labeler.propagation import (
    UNASSIGNED,
    PropagationDecision,
    format_report,
    predictive_entropy,
    propagate,
    propagation_report,
)

probs = arrays(
    np.float32,
    st.tuples(st.integers(1, 30), st.integers(1, 6)),
    # float32 values exactly (newer hypothesis refuses elements the dtype cannot represent); near tau on purpose
    elements=st.sampled_from(
        [float(np.float32(v)) for v in (0.0, 0.1, 0.5, 0.69, 0.7, 0.71, 0.8, 0.95, 1.0)]
    ),
)


@settings(max_examples=200, deadline=None)
@given(P=probs, policy=st.sampled_from(["argmax", "reject"]))
def test_assigns_only_at_or_above_tau(P, policy):
    r = propagate(P, tau=0.7, policy=policy)
    assert len(r) == P.shape[0]
    for d in r:
        row = P[d.index]
        assert d.confidence == pytest.approx(row.max())
        if d.assigned:
            assert row[d.label] >= 0.7 and row[d.label] == row.max()
            assert (row == row.max()).sum() == 1  # never on a tie
            if policy == "reject":
                assert d.n_passing == 1
        else:
            assert row.max() < 0.7 or d.reason in ("tie", "ambiguous_rejected")
        assert d.n_passing == int((row >= 0.7).sum())


def test_tau_is_inclusive_and_below_is_recorded():
    r = propagate(np.array([[0.7, 0.1], [0.69, 0.2]]), tau=0.7)
    assert r[0].label == 0 and r[0].reason == "assigned"
    assert r[1].label is None and r[1].reason == "below_tau" and r[1].confidence == pytest.approx(0.69)


def test_several_passing_categories_take_the_argmax_and_are_flagged():
    P = np.array([[0.75, 0.9, 0.1], [0.8, 0.1, 0.2], [0.85, 0.85, 0.1]])
    r = propagate(P)
    d = r[0]
    assert isinstance(d, PropagationDecision)
    assert d.label == 1 and d.ambiguous and d.n_passing == 2
    assert d.runner_up == 0 and d.runner_up_confidence == pytest.approx(0.75)
    assert r[1].label == 0 and not r[1].ambiguous and r[1].runner_up == 2
    assert r[2].label is None and r[2].reason == "tie" and r[2].ambiguous
    rej = propagate(P, policy="reject")
    assert rej.labels.tolist() == [UNASSIGNED, 0, UNASSIGNED]
    assert rej[0].reason == "ambiguous_rejected"


def test_single_category_and_bad_input():
    r = propagate(np.array([[0.9], [0.3]]))
    assert r.labels.tolist() == [0, UNASSIGNED] and r[0].runner_up is None
    with pytest.raises(ValueError, match="probs"):
        propagate(np.array([0.9, 0.1]))
    with pytest.raises(ValueError, match="probs"):
        propagate(np.array([[1.2, 0.1]]))
    with pytest.raises(ValueError, match="tau"):
        propagate(np.array([[0.9]]), tau=0.0)
    with pytest.raises(ValueError, match="policy"):
        propagate(np.array([[0.9]]), policy="first")


def test_report_counts_and_precision():
    P = np.array(
        [
            [0.9, 0.1, 0.0],
            [0.8, 0.2, 0.0],
            [0.75, 0.1, 0.0],
            [0.1, 0.95, 0.0],
            [0.3, 0.3, 0.2],
            [0.8, 0.72, 0.0],
        ]
    )
    y_true = np.array([0, 0, 1, 1, 2, -1])  # -1: background proposal
    r = propagate(P)
    rep = propagation_report(r, 3, y_true=y_true, class_names=["a", "b", "c"], manual_counts=[5, 5, 5])
    assert rep["gp_labelled"] == [4, 1, 0]  # the paper's "GP Labelled T.E." row
    assert rep["gp_labelled_ambiguous"] == [1, 0, 0]
    assert rep["gp_correct"] == [2, 1, 0]
    assert rep["precision"][0] == pytest.approx(0.5) and rep["precision"][1] == 1.0
    assert rep["precision"][2] is None  # nothing GP-labelled: undefined, not zero
    assert rep["overall_precision"] == pytest.approx(3 / 5)
    assert rep["total_labelled"] == [9, 6, 5] and rep["n_assigned"] == 5
    text = format_report(rep)
    assert "GP labelled" in text and "0.500" in text
    with pytest.raises(ValueError, match="y_true"):
        propagation_report(r, 3, y_true=y_true[:-1])
    with pytest.raises(ValueError, match="num_classes"):
        propagation_report(r, 1)


def test_predictive_entropy_ranks_uncertain_first():
    H = predictive_entropy(np.array([[0.99, 0.01], [0.5, 0.5], [0.8, 0.1]]))
    assert H.argmax() == 1 and H.argmin() == 0


def _blobs(n, d=(20, 10), classes=4, seed=0):
    centres = np.random.default_rng(123).normal(size=(classes, sum(d))) * 3  # same classes in every split
    rng = np.random.default_rng(seed)
    y = np.arange(n) % classes
    return np.abs(centres[y] + rng.normal(size=(n, sum(d)))).astype(np.float32), y


def test_linear_svm_baseline_learns_and_scores():
    X, y = _blobs(200)
    Xt, yt = _blobs(400, seed=1)
    svm = LinearSVMBaseline(num_classes=5, block_dims=(20, 10)).fit(X, y)  # class 4 never labelled
    lab, score = svm.predict(Xt)
    S = svm.decision_function(Xt)
    assert S.shape == (400, 5) and np.isneginf(S[:, 4]).all()
    assert (lab == yt).mean() > 0.9
    np.testing.assert_allclose(score, S.max(1))
    with pytest.raises(ValueError, match="at least 2 classes"):
        LinearSVMBaseline(num_classes=3).fit(X[y == 0], y[y == 0])
    with pytest.raises(ValueError, match="columns"):
        svm.predict(Xt[:, :5])


def test_allowed_mask_restricts_each_row_to_its_categories():
    from services.labeler.propagation import propagate

    P = np.array([[0.9, 0.8, 0.1], [0.2, 0.95, 0.1], [0.9, 0.1, 0.1]], np.float32)
    allowed = np.array([[False, True, False], [True, False, False], [True, True, True]])
    res = propagate(P, tau=0.7, allowed=allowed)
    # row 0 may only be class 1 (0.8 passes), row 1 only class 0 (0.2 does not), row 2 is free
    assert res.labels.tolist() == [1, -1, 0]
    with pytest.raises(ValueError, match="allowed"):
        propagate(P, tau=0.7, allowed=allowed[:2])


def test_exclusive_rule_on_cases_computed_by_hand():
    from services.labeler.propagation import exclusive_probs

    # odds [4, 1, 0] over 1 + 5: one category high and the other not low enough -> 4/6 < tau
    q = exclusive_probs(np.array([[0.8, 0.5, 0.0], [0.9, 0.1, 0.0], [0.8, 0.8, 0.1]]))
    np.testing.assert_allclose(q[0], [4 / 6, 1 / 6, 0.0], rtol=1e-5)
    np.testing.assert_allclose(q[1], [9 / (1 + 9 + 1 / 9), (1 / 9) / (1 + 9 + 1 / 9), 0.0], rtol=1e-5)
    # two categories at 0.8: the binary rule assigns one of them (ambiguous), the exclusive rule neither
    np.testing.assert_allclose(q[2], [4 / (9 + 1 / 9), 4 / (9 + 1 / 9), (1 / 9) / (9 + 1 / 9)], rtol=1e-5)
    r_ovr = propagate(np.array([[0.8, 0.8001, 0.1]]), tau=0.7)
    r_exc = propagate(exclusive_probs(np.array([[0.8, 0.8001, 0.1]])), tau=0.7)
    assert r_ovr[0].assigned and r_ovr[0].ambiguous
    assert not r_exc[0].assigned and r_exc[0].reason == "below_tau"
    assert (q <= np.array([[0.8, 0.5, 0.0], [0.9, 0.1, 0.0], [0.8, 0.8, 0.1]]) + 1e-6).all()


@settings(max_examples=100, deadline=None)
@given(P=probs)
def test_exclusive_probs_are_a_distribution_with_room_for_none(P):
    from services.labeler.propagation import exclusive_probs

    q = exclusive_probs(P)
    assert q.shape == P.shape and (q >= 0).all() and (q.sum(1) <= 1 + 1e-5).all()
    assert ((q > 0.5).sum(1) <= 1).all()  # at tau >= 0.5 at most one category can pass
    assert ((P == 0) <= (q == 0)).all()  # a ruled-out category stays out


def test_track_probs_mean_and_anchors():
    from services.labeler.propagation import track_probs

    P = np.array([[0.9, 0.1], [0.5, 0.5], [0.2, 0.2], [0.6, 0.1], [0.3, 0.9]])
    t = np.array([0, 0, 1, 2, 2])
    np.testing.assert_allclose(track_probs(P, t)[:3], [[0.7, 0.3], [0.7, 0.3], [0.2, 0.2]], rtol=1e-6)
    # track 1 holds a person's label of category 1: it becomes one-hot; track 2's anchors disagree: the mean
    out = track_probs(P, t, anchors=np.array([-1, -1, 1, 0, 1]))
    np.testing.assert_allclose(out[2], [0.0, 1.0])
    np.testing.assert_allclose(out[3:], [[0.45, 0.5], [0.45, 0.5]], rtol=1e-6)
    np.testing.assert_allclose(out[:2], [[0.7, 0.3], [0.7, 0.3]], rtol=1e-6)
    with pytest.raises(ValueError, match="tracks"):
        track_probs(P, t[:3])


def test_decision_probs_applies_capture_then_rule_then_tracks():
    from services.labeler.propagation import decision_probs

    P = np.array([[0.8, 0.8], [0.8, 0.8], [0.99, 0.01]])
    allowed = np.array([[True, False], [True, False], [True, True]])
    # controlled capture rules category 1 out of the first two rows: exclusive then sees odds [4, 0] -> 0.8
    np.testing.assert_allclose(
        decision_probs(P, "exclusive", allowed)[:2], [[0.8, 0.0], [0.8, 0.0]], rtol=1e-5
    )
    free = decision_probs(P, "exclusive")
    np.testing.assert_allclose(free[0], [4 / 9, 4 / 9], rtol=1e-5)
    # rows 0 and 2 are one object: the confident view (q = 99 / (100 + 1/99)) carries the ambiguous one over
    # tau, (4/9 + 0.9899) / 2 = 0.717; row 1, the same probabilities alone, stays unassigned
    tr = decision_probs(P, "exclusive", tracks=np.array([0, 1, 0]))
    q2 = np.array([99.0, 1 / 99]) / (1 + 99 + 1 / 99)
    np.testing.assert_allclose(tr[0], (np.array([4 / 9, 4 / 9]) + q2) / 2, rtol=1e-5)
    assert propagate(tr, tau=0.7).labels.tolist() == [0, -1, 0]
    np.testing.assert_allclose(decision_probs(P, "ovr"), P)
    with pytest.raises(ValueError, match="rule"):
        decision_probs(P, "softmax")  # type: ignore[arg-type]


def test_confident_seeds_one_per_track_surest_first_and_capped():
    from services.labeler.propagation import confident_seeds

    P = np.array(
        [
            [0.95, 0.0],  # 0: track 0
            [0.97, 0.0],  # 1: track 0, surer: taken instead of row 0
            [0.92, 0.0],  # 2: track 1
            [0.91, 0.0],  # 3: track 2, but category 0 is full at per_class=2
            [0.80, 0.0],  # 4: assigned at tau, below min_prob
            [0.0, 0.99],  # 5: track 3
            [0.5, 0.0],  # 6: not assigned
        ],
        np.float32,
    )
    res = propagate(P, 0.7)
    groups = np.array([0, 0, 1, 2, 4, 3, 5])
    assert confident_seeds(res, groups, min_prob=0.9, per_class=2).tolist() == [1, 2, 5]
    assert confident_seeds(res, None, min_prob=0.9, per_class=10).tolist() == [0, 1, 2, 3, 5]
    assert confident_seeds(res, groups, min_prob=0.9, per_class=0).tolist() == []
    eligible = np.array([True, False, True, True, True, True, True])  # row 1 may not seed: row 0 does
    assert confident_seeds(res, groups, min_prob=0.9, per_class=2, eligible=eligible).tolist() == [0, 2, 5]
    with pytest.raises(ValueError, match="groups"):
        confident_seeds(res, groups[:3])
    with pytest.raises(ValueError, match="min_prob"):
        confident_seeds(res, groups, min_prob=0.0)
