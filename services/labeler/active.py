"""What to label next (active learning) before the GP has an opinion: k-center greedy on the features.

Farthest-first traversal from the proposals people labelled covers the feature space with few labels (the
GP's entropy order takes over once a propagation ran: `Labeler.suggest`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from services.labeler.propagation_run import TRAIN_SOURCES

if TYPE_CHECKING:
    from services.labeler.features import FeatureMatrix
    from services.labeler.store import ProposalRecord, ProposalStore

KCENTER_POOL = 5000  # k-center runs on at most this many candidates (random subset beyond)


def kcenter(
    store: ProposalStore, fm: FeatureMatrix | None, recs: Sequence[ProposalRecord], n: int
) -> list[dict[str, Any]]:
    """n of ``recs`` in k-center greedy order (farthest-first from the people's labels, or from the most typical
    proposal when nothing is labelled) on ``fm``'s features; those without features follow by objectness."""
    rows = np.array([r.id - 1 for r in recs], dtype=np.int64)
    ok = fm.has(rows) if fm is not None else np.zeros(len(recs), bool)
    with_f = [r for r, h in zip(recs, ok, strict=True) if h]
    rest = sorted((r for r, h in zip(recs, ok, strict=True) if not h), key=lambda r: -r.score)
    out: list[dict[str, Any]] = []
    if with_f:
        rng = np.random.default_rng(0)
        if len(with_f) > KCENTER_POOL:
            with_f = [with_f[i] for i in sorted(rng.choice(len(with_f), KCENTER_POOL, replace=False))]
        X = fm.get([r.id - 1 for r in with_f]).astype(np.float32)
        lab = store.current_labels(TRAIN_SOURCES)
        lab_rows = [r["row"] - 1 for r in lab]
        lab_rows = [r for r, h in zip(lab_rows, fm.has(lab_rows), strict=True) if h] if lab_rows else []
        sqn = (X * X).sum(1)
        d = np.full(len(X), np.inf, np.float32)
        if lab_rows:
            C0 = fm.get(lab_rows).astype(np.float32)
            for i in range(0, len(C0), 256):
                c = C0[i : i + 256]
                d = np.minimum(d, (sqn[:, None] + (c * c).sum(1)[None] - 2 * X @ c.T).min(1))
        else:  # nothing labelled: start from the most typical proposal (nearest the mean)
            i = int(np.argmin(((X - X.mean(0)) ** 2).sum(1)))
            out.append(
                {
                    "proposal_id": with_f[i].proposal_id,
                    "id": with_f[i].id,
                    "score": None,
                    "method": "k-center",
                }
            )
            d = np.maximum(sqn + sqn[i] - 2 * X @ X[i], 0.0)
            d[i] = -1.0
        for _ in range(min(n, len(X)) - len(out)):
            i = int(np.argmax(d))
            out.append(
                {
                    "proposal_id": with_f[i].proposal_id,
                    "id": with_f[i].id,
                    "score": float(np.sqrt(max(d[i], 0.0))) if np.isfinite(d[i]) else None,
                    "method": "k-center",
                }
            )
            dd = np.maximum(sqn + sqn[i] - 2 * X @ X[i], 0.0)
            d = np.minimum(d, dd)
            d[i] = -1.0
    for r in rest[: n - len(out)]:
        out.append({"proposal_id": r.proposal_id, "id": r.id, "score": r.score, "method": "objectness"})
    return out
