"""`run_labeler_store_bench`: the labeler's service-side costs (the GPC itself is bench.py's).

* ingest: ProposalSets/s and proposals/s into a fresh store, for each durability policy;
* propagation service flow on fake features: features read, GPC fit, prediction, recording every decision
  and the gp labels (the store writes), at a configurable number of proposals;
* the web/bus list query (one page, SQL-paged) at that size.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.labeler.core import Labeler, LabelerSettings
from services.labeler.features import static_feature_fn
from services.labeler.params import ListQuery
from synth.proposals import fake_projection, fake_proposal_set


def _ingest_rate(
    root: Path, durability: str, n_sets: int, per_set: int, crop: int, batch: int = 1
) -> dict[str, float]:
    """batch > 1: that many sets per transaction (the node's group commit when sets queue up)."""
    lab = Labeler(root, LabelerSettings(durability=durability))
    sets = [fake_proposal_set(s, n=per_set, crop=crop)[0] for s in range(n_sets)]
    t = time.perf_counter()
    for i in range(0, n_sets, batch):
        lab.ingest_many(sets[i : i + batch])
    dt = time.perf_counter() - t
    lab.close()
    return {
        "sets_per_s": n_sets / dt,
        "proposals_per_s": n_sets * per_set / dt,
        "ms_per_set": 1e3 * dt / n_sets,
    }


def run_labeler_store_bench(
    n_sets: int = 200,
    per_set: int = 10,
    crop: int = 64,
    n_proposals: int = 20_000,
    n_manual: int = 500,
    feature_dim: int = 64,
    gpc_max_iter: int = 20,
    root: str | None = None,
) -> dict[str, Any]:
    base = Path(root or tempfile.mkdtemp(prefix="labeler-bench-"))
    out: dict[str, Any] = {
        "settings": dict(
            n_sets=n_sets,
            per_set=per_set,
            crop=crop,
            n_proposals=n_proposals,
            n_manual=n_manual,
            feature_dim=feature_dim,
            gpc_max_iter=gpc_max_iter,
        )
    }
    try:
        for dur in ("full", "normal"):
            out[f"ingest_{dur}"] = _ingest_rate(base / f"ingest-{dur}", dur, n_sets, per_set, crop)
            out[f"ingest_{dur}_batch16"] = _ingest_rate(
                base / f"ingest-{dur}-b", dur, n_sets, per_set, crop, 16
            )

        # propagation flow: a store of n_proposals with fake features (small crops to keep the setup short)
        lab = Labeler(
            base / "prop",
            LabelerSettings(durability="normal", gpc_max_iter=gpc_max_iter),
            feature_fn=static_feature_fn(fake_projection(feature_dim), "fake-v1", (feature_dim, feature_dim)),
        )
        truth: dict[str, str] = {}
        t = time.perf_counter()
        per = 20
        for s in range(-(-n_proposals // per)):
            ps, tr = fake_proposal_set(s, n=per)
            lab.ingest(ps)
            truth.update({p.proposal_id: c for p, c in zip(ps.proposals, tr, strict=True)})
        out["setup_ingest_with_features_s"] = time.perf_counter() - t
        rng = np.random.default_rng(0)
        manual = rng.choice(list(truth), size=min(n_manual, len(truth)), replace=False)
        lab.store.label_many([(p, truth[p]) for p in manual])
        lab.store.set_ground_truth(truth)
        t = time.perf_counter()
        rep = lab.propagate(update_features=False)
        out["propagate"] = {
            "total_s": time.perf_counter() - t,
            "fit_s": rep["time_fit_s"],
            "predict_s": rep["time_predict_s"],
            "record_s": rep["time_total_s"] - rep["time_fit_s"] - rep["time_predict_s"],
            "n_proposals": rep["n_proposals"],
            "n_assigned": rep["n_assigned"],
            "overall_precision": rep["overall_precision"],
        }
        t = time.perf_counter()
        lab.list_items(ListQuery(filter="unlabelled", offset=100, limit=60))
        out["list_page_s"] = time.perf_counter() - t
        t = time.perf_counter()
        lab.suggest(20)
        out["suggest_s"] = time.perf_counter() - t
        lab.close()
    finally:
        if root is None:
            shutil.rmtree(base, ignore_errors=True)
    return out
