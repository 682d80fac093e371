"""An upper bound that separates detection from recognition: the recognizer on *oracle proposals*.

Every ground-truth object of a test frame becomes one proposal (common/gtprops.py: the mask, crops cut as the
segmenter cuts them); the recognizer classifies them and the result is scored as the live stream is. The gap
between this and the live score is what the segmenter's proposals cost; the gap to 100% is recognition's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from common.gtprops import gt_proposal_set
from common.messages import ProposalSet
from evaluation.curve import recognizer_predictions
from evaluation.scoring import GroundTruthCache, SystemScorer


def oracle_sets(gt: GroundTruthCache, frames: Sequence[tuple[str, int]], crop_size: int) -> list[ProposalSet]:
    out = []
    for video, index in frames:
        rd = gt.reader(video)
        pset, _ = gt_proposal_set(
            rd[index], rd.intrinsics, rd.manifest.depth_scale, crop_size, camera_id="oracle", video=video
        )
        out.append(pset)
    return out


def oracle_scores(
    rec: Any,
    gt: GroundTruthCache,
    frames: Sequence[tuple[str, int]],
    crop_size: int = 224,
    n_boot: int = 1000,
) -> dict[str, Any]:
    """Scores of recognizer core `rec` on oracle proposals of the given test frames."""
    sets = oracle_sets(gt, frames, crop_size)
    preds = recognizer_predictions(rec, sets)
    sc = SystemScorer()
    for ps in sets:
        gi, gc = gt(ps.video, ps.frame_index)
        sc.add(ps, *preds[(ps.video, ps.frame_index)], gi, gc, gt.instance_names(ps.video))
    s = sc.summary(n_boot)
    s["proposals"] = sum(len(p.proposals) for p in sets)
    return s
