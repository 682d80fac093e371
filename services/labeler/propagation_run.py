"""One propagation run over the store, as named steps. `Labeler.propagate` (core.py) runs them in this order:

1. ``fit``       one-vs-rest GPCs (gpc/) with ML-II on the people's labels (manual/import) and their current
                 features; ``save_gp`` keeps the fitted model under ``gp/<model id>.npz``.
2. ``predict``   every other proposal that has features: probabilities (N, C) and predictive entropy.
3. ``decide``    a category or none per proposal: the tau rule of propagation.py, restricted by the videos'
                 capture declarations (the paper's controlled capture).
   ``refit``     (settings.refit_rounds times) the surest decisions, one view per object track, join the
                 people's labels as training points of a new fit (``refit_seeds``); predict and decide again.
4. ``record_labels``  assigned -> a ``gp`` label, no longer assigned but GP-labelled before -> label removed,
                 as one undoable event; a person's label given while the GP was fitting wins.
5. ``evaluate``  the report: GP labels per category and, where ground truth is known, precision and recall of
                 the decisions just made.
6. ``record_run``  the run (settings + report) and every decision, assigned or not, with its confidence.

Each step takes the store or arrays it needs and returns a small value, so it reads, tests and changes on its
own: a different decision rule is a different ``decide`` (it gets the store, so it may look at videos,
frames or tracks); the steps after it only see the `PropagationResult` it returns.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.labeler.propagation import (
    REASONS,
    PropagationResult,
    predictive_entropy,
    propagate,
    propagation_report,
)
from services.labeler.store import LabelerError, ProposalStore

if TYPE_CHECKING:
    from services.labeler.core import LabelerSettings
    from services.labeler.features import FeatureMatrix
    from services.labeler.gpc import GPCConfig

TRAIN_SOURCES = ("manual", "import")  # the GP learns from people's labels, never from its own


# --- 1. fit ---------------------------------------------------------------------------------------------
@dataclass
class TrainingSet:
    rows: np.ndarray  # (M,) int64 feature rows (proposal row id - 1)
    y: np.ndarray  # (M,) int64 class index
    ids: list[str]  # proposal ids


@dataclass
class Fitted:
    gpc: Any  # OneVsRestGPC (gpc/ loads torch, so it is imported only when a run fits)
    fit: dict[str, Any]  # what OneVsRestGPC.fit reported (log marginal likelihood, hyperparameters...)
    train: TrainingSet  # the people's labels: the anchors of their tracks, never predicted
    time_s: float

    @property
    def gp_model_id(self) -> str:
        return self.gpc.model_id


def training_set(store: ProposalStore, fm: FeatureMatrix) -> TrainingSet:
    """People's current labels (TRAIN_SOURCES) of proposals that have features of ``fm``'s model."""
    labs = store.current_labels(TRAIN_SOURCES)
    rows = np.array([r["row"] - 1 for r in labs], dtype=np.int64)
    have = fm.has(rows) if len(rows) else np.zeros(0, bool)
    labs = [r for r, h in zip(labs, have, strict=True) if h]
    y = np.array([store.classes.index(r["label"]) for r in labs], dtype=np.int64)
    return TrainingSet(rows[have], y, [r["proposal_id"] for r in labs])


def load_gpc():
    """The gpc package. It imports torch (seconds, once per process), so a caller timing a run loads it first."""
    from services.labeler import gpc

    return gpc


def gpc_config(settings: LabelerSettings) -> GPCConfig:
    """The GPCConfig the labeler fits with; offline evaluations call this too, so they fit as the service does."""
    return load_gpc().GPCConfig(
        max_iter=settings.gpc_max_iter,
        chunk_size=settings.predict_chunk,
        log_alpha_bound=settings.gpc_log_alpha_bound,
    )


def fit(
    store: ProposalStore, fm: FeatureMatrix, settings: LabelerSettings, seeds: TrainingSet | None = None
) -> Fitted:
    """GPCs on the people's labels, plus `seeds` (refit) as further training points when given."""
    gpc_mod = load_gpc()
    train = training_set(store, fm)
    if len(train.rows) < 2:
        raise LabelerError(
            f"propagate: need at least 2 labelled proposals with features, have {len(train.rows)}"
        )
    gpc = gpc_mod.OneVsRestGPC(
        len(store.classes),
        fm.block_dims,
        device=settings.device,
        config=gpc_config(settings),
    )
    rows, y = train.rows, train.y
    if seeds is not None and len(seeds.rows):
        rows, y = np.concatenate([rows, seeds.rows]), np.concatenate([y, seeds.y])
    t = time.perf_counter()
    info = gpc.fit(fm.get(rows), y, optimize=settings.optimize)
    return Fitted(gpc, info, train, time.perf_counter() - t)


def refit_seeds(
    pred: Predictions, result: PropagationResult, track_of: dict[str, int] | None, settings: LabelerSettings
) -> TrainingSet:
    """The decisions a refit trains on (propagation.confident_seeds): one view per object track."""
    from services.labeler.propagation import confident_seeds
    from services.labeler.tracks import track_ids

    if pred.rows is None:
        raise LabelerError("refit: the predictions carry no feature rows")
    groups = track_ids(track_of, pred.ids) if track_of else None
    pick = confident_seeds(result, groups, settings.refit_min_prob, settings.refit_per_class)
    return TrainingSet(pred.rows[pick], result.labels[pick].astype(np.int64), [pred.ids[i] for i in pick])


def save_gp(folder: Path, fitted: Fitted) -> Path:
    """The fitted model as ``<folder>/<model id>.npz``: arrays, plus the rest (and the fit report) as JSON."""
    sd = fitted.gpc.state_dict()
    arrays = {k: np.asarray(v) for k, v in sd.items() if isinstance(v, np.ndarray)}
    meta = {k: v for k, v in sd.items() if not isinstance(v, np.ndarray)}
    meta["fit"] = {k: v for k, v in fitted.fit.items() if k != "ep_iterations"}
    p = Path(folder) / f"{fitted.gp_model_id}.npz"
    np.savez(p, __meta__=np.array(json.dumps(meta)), **arrays)
    return p


def load_gp(folder: Path, gp_model_id: str, device: str = "cpu"):
    p = Path(folder) / f"{gp_model_id}.npz"
    if not p.exists():
        raise LabelerError(f"gp_model_id: no saved GP model {gp_model_id!r}")
    with np.load(p) as z:
        meta = json.loads(str(z["__meta__"]))
        meta.pop("fit", None)
        meta.update({k: z[k] for k in z.files if k != "__meta__"})
    return load_gpc().OneVsRestGPC.from_state_dict(meta, device=device)


# --- 2. predict -----------------------------------------------------------------------------------------
@dataclass
class Predictions:
    ids: list[str]  # the proposals to decide: not in the training set, with features
    probs: np.ndarray  # (N, C) one-vs-rest probabilities
    entropy: np.ndarray  # (N,) predictive entropy (nats), the active-learning score
    time_s: float
    train_probs: np.ndarray | None = None  # (M, C) the training examples' own probabilities (track anchors)
    rows: np.ndarray | None = None  # (N,) feature rows of `ids`


def predict(
    store: ProposalStore, fm: FeatureMatrix, fitted: Fitted, settings: LabelerSettings, progress: bool = False
) -> Predictions:
    """Probabilities of every stored proposal that has features and is not a training example."""
    train = set(fitted.train.ids)
    target = [(rid, pid) for rid, pid in store.all_rows() if pid not in train]
    rows = np.array([rid - 1 for rid, _ in target], dtype=np.int64)
    has = fm.has(rows) if len(rows) else np.zeros(0, bool)
    ids = [pid for (_, pid), h in zip(target, has, strict=True) if h]
    t = time.perf_counter()
    # the whole matrix in chunks (one pass over the memmap), then the rows wanted
    P_all = fitted.gpc.predict_proba(
        fm.matrix(store.max_row()), chunk_size=settings.predict_chunk, progress=progress
    )
    P = P_all[rows[has]]
    dt = time.perf_counter() - t
    ent = predictive_entropy(P) if len(P) else np.zeros(0)
    return Predictions(ids, P, ent, dt, P_all[fitted.train.rows], rows[has])


# --- 3. decide ------------------------------------------------------------------------------------------
def capture_mask(store: ProposalStore, ids: Sequence[str]) -> np.ndarray | None:
    """(N, C) categories each proposal may take: its video's capture category, or all when undeclared;
    None when no video is declared."""
    caps = store.captures()
    if not caps:
        return None
    allowed = np.ones((len(ids), len(store.classes)), dtype=bool)
    for i, video in enumerate(store.videos_of(list(ids))):
        cat = caps.get(video)
        if cat is not None:
            allowed[i] = False
            allowed[i, store.classes.index(cat)] = True
    return allowed


def decide(
    store: ProposalStore,
    pred: Predictions,
    tau: float,
    policy: str,
    controlled: bool = True,
    *,
    poses: Any = None,
    train: TrainingSet | None = None,
    rule: str = "ovr",
    tracks: bool = False,
    radius: float | None = None,
    track_of: tuple[dict[str, int], int] | None = None,
) -> tuple[PropagationResult, dict[str, Any] | None]:
    """A category (or none) for every predicted proposal, and a summary of the object tracks used (None
    without). With ``controlled``, a proposal of a video declared as captured with one category may only get
    that one; then the multi-class ``rule`` over the one-vs-rest probabilities, and with ``tracks`` (needs the
    labeler's ``poses`` and the ``train`` set) one decision per object track (services/labeler/tracks.py);
    last propagation.propagate's tau rule."""
    from services.labeler.propagation import decision_probs
    from services.labeler.tracks import DEFAULT_RADIUS_M, decision_probs_for

    allowed = capture_mask(store, pred.ids) if controlled else None
    info = None
    if tracks and poses is not None and train is not None and pred.train_probs is not None:
        probs, info = decision_probs_for(
            store, poses, pred.probs, pred.ids, pred.train_probs, train.y, train.ids, allowed,
            rule=rule, tracks=True, radius=DEFAULT_RADIUS_M if radius is None else radius, track_of=track_of,
        )  # fmt: skip
    else:
        probs = decision_probs(pred.probs, rule, allowed)  # type: ignore[arg-type]
    # ruled-out categories are already 0 in probs: tau > 0 never picks them
    res = propagate(probs, tau=tau, policy=policy)  # type: ignore[arg-type]
    return res, info


# --- 4. record the labels -------------------------------------------------------------------------------
@dataclass
class LabelChanges:
    items: list[tuple[str, str | None]]  # (proposal id, new gp label or None = remove it)
    confidence: list[float]
    event_id: str | None = None  # the label event, once written (None: nothing changed)

    @property
    def ids(self) -> list[str]:
        return [pid for pid, _ in self.items]


def label_changes(
    ids: Sequence[str], result: PropagationResult, classes: Sequence[str], gp_labelled: set[str]
) -> LabelChanges:
    """Assigned -> that gp label; not assigned but GP-labelled now (``gp_labelled``) -> the label is removed."""
    items: list[tuple[str, str | None]] = []
    confs: list[float] = []
    for pid, lab, conf in zip(ids, result.labels, result.confidence, strict=True):
        if lab >= 0:
            items.append((pid, classes[int(lab)]))
            confs.append(float(conf))
        elif pid in gp_labelled:
            items.append((pid, None))
            confs.append(float(conf))
    return LabelChanges(items, confs)


def record_labels(
    store: ProposalStore,
    ids: Sequence[str],
    result: PropagationResult,
    gp_model_id: str,
    run_id: str,
) -> LabelChanges:
    """Write the label changes as one ``gp`` event (durable on return); a person's label wins inside the
    transaction, so one given while the GP was fitting stays."""
    gp_labelled = {r["proposal_id"] for r in store.current_labels(["gp"])}
    changes = label_changes(ids, result, store.classes, gp_labelled)
    if changes.items:
        changes.event_id = store.label_many(
            changes.items,
            source="gp",
            confidence=changes.confidence,
            gp_model_id=gp_model_id,
            user="propagation",
            note=f"run {run_id} tau={result.tau}",
            protect=TRAIN_SOURCES,
        )
    return changes


# --- 5. evaluate ----------------------------------------------------------------------------------------
def evaluate(
    result: PropagationResult,
    ids: Sequence[str],
    classes: Sequence[str],
    train_y: np.ndarray,
    ground_truth: dict[str, str | None],
) -> dict[str, Any]:
    """propagation_report of the decisions; where ``ground_truth`` knows a decided proposal, the precision and
    recall of those decisions (``precision_over``: how many were scored)."""
    C = len(classes)
    rep = propagation_report(
        result, C, class_names=list(classes), manual_counts=np.bincount(train_y, minlength=C)
    )
    gt_idx = [i for i, pid in enumerate(ids) if pid in ground_truth]
    if gt_idx:
        yt = np.array(
            [-1 if ground_truth[ids[i]] is None else classes.index(ground_truth[ids[i]]) for i in gt_idx]
        )
        gtrep = propagation_report(result.take(gt_idx), C, y_true=yt, class_names=list(classes))
        rep.update({k: gtrep[k] for k in ("precision", "overall_precision", "recall", "gp_correct")})
        rep["precision_over"] = len(gt_idx)
    return rep


# --- 6. record the run ----------------------------------------------------------------------------------
def decision_rows(
    ids: Sequence[str], result: PropagationResult, entropy: np.ndarray, classes: Sequence[str]
) -> list[tuple]:
    """One gp_decisions row per proposal: (id, label, confidence, top, runner_up, runner_up_confidence,
    n_passing, reason, entropy), categories by name."""
    return [
        (
            pid,
            None if lab < 0 else classes[int(lab)],
            float(c),
            classes[int(tp)],
            None if ru < 0 else classes[int(ru)],
            float(rc),
            int(npass),
            REASONS[int(rs)],
            float(e),
        )
        for pid, lab, c, tp, ru, rc, npass, rs, e in zip(
            ids,
            result.labels,
            result.confidence,
            result.top,
            result.runner_up,
            result.runner_up_confidence,
            result.n_passing,
            result.reason,
            entropy,
            strict=True,
        )
    ]


def record_run(
    store: ProposalStore,
    run_id: str,
    fitted: Fitted,
    feature_model: str,
    pred: Predictions,
    result: PropagationResult,
    report: dict[str, Any],
    event_id: str | None,
) -> None:
    """The run and every decision, in one transaction; it becomes the store's last run."""
    store.record_gp_run(
        run_id,
        fitted.gp_model_id,
        feature_model,
        result.tau,
        result.policy,
        int(len(fitted.train.y)),
        decision_rows(pred.ids, result, pred.entropy, store.classes),
        report,
        event_id,
    )
