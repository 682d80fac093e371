"""Ground truth of a proposal from a labelled video: used to play the human and to score GP labels.

A proposal's *true class* is the category that covers most of its mask pixels (a fragment of a can is a
can); proposals that are mostly background have no true class. A person labelling proposals only labels
clean objects: those whose mask overlaps one ground-truth instance with IoU >= `clean_iou`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.categories import CATEGORIES


@dataclass(frozen=True)
class ProposalTruth:
    category: str | None  # majority category of the mask pixels; None = mostly background
    majority_share: float
    instance_id: int  # best-overlapping GT instance (0 = none)
    iou: float  # IoU with that instance

    def is_clean(self, clean_iou: float = 0.5) -> bool:
        return self.category is not None and self.iou >= clean_iou


def proposal_truth(mask: np.ndarray, instance: np.ndarray, category: np.ndarray) -> ProposalTruth:
    """Match one proposal mask (H, W bool) against GT instance ids and category ids of the same frame."""
    area = int(mask.sum())
    if area == 0:
        return ProposalTruth(None, 0.0, 0, 0.0)
    cats = category[mask]
    counts = np.bincount(cats.astype(np.int64), minlength=len(CATEGORIES) + 1)
    fg = counts[1:]
    best_cat = int(np.argmax(fg)) + 1 if fg.sum() else 0
    share = float(counts[best_cat] / area) if best_cat else 0.0
    name = CATEGORIES[best_cat - 1] if best_cat and share >= 0.5 else None
    ids, inter = np.unique(instance[mask], return_counts=True)
    best_iou, best_id = 0.0, 0
    for iid, n in zip(ids.tolist(), inter.tolist(), strict=True):
        if iid == 0:
            continue
        union = area + int((instance == iid).sum()) - n
        iou = n / union
        if iou > best_iou:
            best_iou, best_id = iou, iid
    return ProposalTruth(name, share, best_id, best_iou)
