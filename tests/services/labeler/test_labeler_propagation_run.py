"""The propagation run's steps on their own: decide (tau, competing categories, controlled capture), the label
changes and how they are recorded, the evaluation against ground truth, and the decision rows."""

from __future__ import annotations

import numpy as np
import pytest

from services.labeler import propagation_run as run
from services.labeler.propagation import REASONS, propagate
from services.labeler.store import ProposalStore
from synth.proposals import fake_proposal_set

CLASSES = ("a", "b", "c")


@pytest.fixture
def store(tmp_path):
    """Six proposals: three of video 'v1', three of 'v2'."""
    s = ProposalStore(tmp_path, durability="normal", classes=CLASSES)
    s.ingest(fake_proposal_set(0, n=3, video="v1", classes=CLASSES)[0])
    s.ingest(fake_proposal_set(1, n=3, video="v2", classes=CLASSES)[0])
    yield s
    s.close()


def ids_of(store: ProposalStore) -> list[str]:
    return [pid for _, pid in store.all_rows()]


def preds(ids: list[str], probs) -> run.Predictions:
    P = np.asarray(probs, dtype=np.float32)
    return run.Predictions(list(ids), P, np.zeros(len(ids)), 0.0)


def test_decide_assigns_at_tau_and_records_below_it(store):
    ids = ids_of(store)[:3]
    r, _ = run.decide(store, preds(ids, [[0.7, 0.1, 0.0], [0.69, 0.2, 0.1], [0.1, 0.95, 0.3]]), 0.7, "argmax")
    assert r.labels.tolist() == [0, -1, 1]
    assert [REASONS[i] for i in r.reason] == ["assigned", "below_tau", "assigned"]
    assert r.confidence[1] == pytest.approx(0.69)  # unassigned, still recorded with its confidence
    assert r.tau == 0.7 and r.policy == "argmax"


def test_decide_competing_categories_follow_the_policy(store):
    ids = ids_of(store)[:3]
    P = [[0.9, 0.8, 0.1], [0.75, 0.75, 0.1], [0.2, 0.3, 0.95]]  # two pass; an exact tie; one passes
    a, _ = run.decide(store, preds(ids, P), 0.7, "argmax")
    assert a.labels.tolist() == [0, -1, 2]
    assert a.ambiguous.tolist() == [True, True, False]
    assert a.runner_up[0] == 1 and a.runner_up_confidence[0] == pytest.approx(0.8)
    assert REASONS[a.reason[1]] == "tie"
    r, _ = run.decide(store, preds(ids, P), 0.7, "reject")
    assert r.labels.tolist() == [-1, -1, 2]
    assert [REASONS[i] for i in r.reason] == ["ambiguous_rejected", "tie", "assigned"]


def test_decide_keeps_a_captured_video_to_its_category(store):
    ids = ids_of(store)  # first three: v1, last three: v2
    store.set_capture("v1", "c")
    P = [[0.9, 0.1, 0.8]] * 3 + [[0.9, 0.1, 0.8]] * 3
    r, _ = run.decide(store, preds(ids, P), 0.7, "argmax")
    assert r.labels.tolist() == [2, 2, 2, 0, 0, 0]  # v1 may only be 'c'; v2 competes over every category
    assert r.n_passing.tolist() == [1, 1, 1, 2, 2, 2]
    free, _ = run.decide(store, preds(ids, P), 0.7, "argmax", controlled=False)
    assert free.labels.tolist() == [0] * 6
    low, _ = run.decide(store, preds(ids[:1], [[0.9, 0.1, 0.5]]), 0.7, "argmax")
    assert low.labels.tolist() == [-1]  # its own category is below tau: nothing, not the other class


def test_capture_mask_is_none_without_declarations(store):
    assert run.capture_mask(store, ids_of(store)) is None
    store.set_capture("v2", "b")
    m = run.capture_mask(store, ids_of(store))
    assert m.shape == (6, 3) and m[:3].all() and m[3:].tolist() == [[False, True, False]] * 3


def test_label_changes_add_assigned_and_remove_stale_gp_labels():
    res = propagate(np.array([[0.9, 0.1, 0.0], [0.2, 0.3, 0.1], [0.1, 0.2, 0.3]]), tau=0.7)
    ch = run.label_changes(["p0", "p1", "p2"], res, CLASSES, gp_labelled={"p1"})
    assert ch.items == [("p0", "a"), ("p1", None)]  # p2: unassigned and never GP-labelled, untouched
    assert ch.confidence == pytest.approx([0.9, 0.3])
    assert ch.ids == ["p0", "p1"] and ch.event_id is None


def test_record_labels_is_one_event_and_never_overwrites_a_person(store):
    ids = ids_of(store)[:3]
    store.label([ids[2]], "b", source="manual", user="ann")  # a person labelled it while the GP was fitting
    res = propagate(np.array([[0.9, 0.1, 0.0], [0.1, 0.8, 0.0], [0.95, 0.0, 0.0]]), tau=0.7)
    ch = run.record_labels(store, ids, res, gp_model_id="gp1", run_id="r1")
    assert ch.event_id is not None
    cur = {r["proposal_id"]: r for r in store.current_labels()}
    assert (cur[ids[0]]["label"], cur[ids[0]]["source"], cur[ids[0]]["gp_model_id"]) == ("a", "gp", "gp1")
    assert cur[ids[1]]["label"] == "b" and cur[ids[1]]["confidence"] == pytest.approx(0.8)
    assert (cur[ids[2]]["label"], cur[ids[2]]["source"]) == ("b", "manual")
    ev = store.events(limit=1)[0]
    assert (ev["event_id"], ev["source"], ev["user"], ev["n"]) == (ch.event_id, "gp", "propagation", 2)
    assert ev["note"] == "run r1 tau=0.7"
    # a later run where ids[0] no longer passes: its GP label goes, the others stay
    res2 = propagate(np.array([[0.5, 0.1, 0.0], [0.1, 0.8, 0.0], [0.95, 0.0, 0.0]]), tau=0.7)
    run.record_labels(store, ids, res2, gp_model_id="gp2", run_id="r2")
    cur = {r["proposal_id"]: r for r in store.current_labels()}
    assert ids[0] not in cur and cur[ids[1]]["gp_model_id"] == "gp2"
    store.undo()  # one undoable event
    assert {r["proposal_id"]: r["gp_model_id"] for r in store.current_labels(["gp"])}[ids[0]] == "gp1"


def test_record_labels_writes_nothing_when_nothing_changes(store):
    ids = ids_of(store)[:2]
    res = propagate(np.array([[0.5, 0.1, 0.0], [0.1, 0.6, 0.0]]), tau=0.7)
    ch = run.record_labels(store, ids, res, gp_model_id="gp1", run_id="r1")
    assert ch.items == [] and ch.event_id is None and store.events() == []


def test_evaluate_scores_only_decisions_with_ground_truth():
    P = np.array([[0.9, 0.0, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 0.9], [0.8, 0.0, 0.0], [0.1, 0.1, 0.1]])
    res = propagate(P, tau=0.7)
    ids = ["p0", "p1", "p2", "p3", "p4"]
    gt = {"p0": "a", "p1": "c", "p3": None, "p4": "b", "other": "a"}  # p3 is background; p2 unknown
    rep = run.evaluate(res, ids, CLASSES, train_y=np.array([0, 0, 1]), ground_truth=gt)
    assert rep["gp_labelled"] == [2, 1, 1] and rep["manual_labelled"] == [2, 1, 0]
    assert rep["precision_over"] == 4
    assert rep["gp_correct"] == [1, 0, 0]
    assert rep["precision"] == [0.5, 0.0, None]  # scored: p0 right, p3 background, p1 wrong; 'c' unscored
    assert rep["overall_precision"] == pytest.approx(1 / 3)
    assert rep["recall"] == [1.0, 0.0, 0.0]
    assert "precision_over" not in run.evaluate(res, ids, CLASSES, np.array([0, 1]), {})


def test_take_equals_deciding_the_rows_alone():
    rng = np.random.default_rng(3)
    P = rng.choice([0.0, 0.5, 0.7, 0.75, 0.9], size=(40, 3))
    idx = [0, 5, 7, 7, 39]
    for policy in ("argmax", "reject"):
        a, b = propagate(P, 0.7, policy).take(idx), propagate(P[idx], 0.7, policy)
        for f in ("labels", "confidence", "top", "runner_up", "runner_up_confidence", "n_passing", "reason"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert (a.tau, a.policy) == (b.tau, b.policy)


def test_decision_rows_name_the_categories():
    res = propagate(np.array([[0.9, 0.8, 0.0], [0.1, 0.2, 0.3]]), tau=0.7)
    rows = run.decision_rows(["p0", "p1"], res, np.array([1.5, 2.0]), CLASSES)
    assert rows[0] == ("p0", "a", pytest.approx(0.9), "a", "b", pytest.approx(0.8), 2, "assigned", 1.5)
    assert rows[1] == ("p1", None, pytest.approx(0.3), "c", "b", pytest.approx(0.2), 0, "below_tau", 2.0)


def test_ml2_keeps_the_signal_variance_within_the_labelers_bound(monkeypatch):
    """Few labels on clean clusters: unbounded ML-II inflates a task's prior variance (it then claims far
    neighbours); the labeler's bound holds it, and the labeler's fit passes the bound on."""
    from services.labeler.core import DEFAULT_LOG_ALPHA_BOUND, LabelerSettings
    from services.labeler.gpc import GPCConfig, OneVsRestGPC
    from services.labeler.node import LabelerCoreConfig

    rng = np.random.default_rng(0)
    centres = rng.normal(0.0, 3.0, (3, 8))
    X = np.concatenate([c + 0.05 * rng.normal(size=(4, 8)) for c in centres]).astype(np.float32)
    y = np.repeat(np.arange(3), 4)
    log_alpha = lambda g: g.theta[:, : g.kernel.num_blocks].abs().max().item()  # noqa: E731
    free = OneVsRestGPC(3, (4, 4))
    free.fit(X, y)
    bounded = OneVsRestGPC(3, (4, 4), config=GPCConfig(log_alpha_bound=DEFAULT_LOG_ALPHA_BOUND))
    bounded.fit(X, y)
    assert log_alpha(free) > DEFAULT_LOG_ALPHA_BOUND + 0.1
    assert log_alpha(bounded) <= DEFAULT_LOG_ALPHA_BOUND + 1e-9
    # the service's config and the core's settings carry it to the GPC the labeler fits
    assert LabelerCoreConfig().to_core().gpc_log_alpha_bound == DEFAULT_LOG_ALPHA_BOUND
    seen = {}

    class Stop(Exception):
        pass

    class Spy:
        def OneVsRestGPC(self, *a, config, **k):  # noqa: N802
            seen["bound"] = config.log_alpha_bound
            raise Stop

    Spy.GPCConfig = GPCConfig
    monkeypatch.setattr(run, "load_gpc", lambda: Spy())
    monkeypatch.setattr(run, "training_set", lambda s, f: run.TrainingSet(np.arange(3), np.arange(3), ["a"] * 3))

    class FM:  # stands for the store (its classes) and the feature matrix (its block dims)
        classes, block_dims = CLASSES, (4, 4)

    with pytest.raises(Stop):
        run.fit(FM(), FM(), LabelerSettings(gpc_log_alpha_bound=0.25))
    assert seen["bound"] == 0.25
