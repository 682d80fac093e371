"""Pictures of the segmenter's output: proposals filled in colour over the frame, ground truth in white."""

from __future__ import annotations

import cv2
import numpy as np

from common.messages import Frame, ProposalSet
from services.segmenter.core import labels_from_proposals


def _palette(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.integers(60, 255, (max(n, 1) + 1, 3)).astype(np.uint8)


def overlay_image(
    color: np.ndarray, pred: np.ndarray, gt: np.ndarray | None = None, alpha: float = 0.55
) -> np.ndarray:
    """RGB image with proposals filled in colour, their contours, and ground-truth contours in white."""
    out = color.copy()
    pal = _palette(int(pred.max()))
    sel = pred > 0
    out[sel] = ((1 - alpha) * color[sel] + alpha * pal[pred[sel]]).astype(np.uint8)
    for k in range(1, int(pred.max()) + 1):
        m = (pred == k).astype(np.uint8)
        if m.any():
            cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(out, cs, -1, tuple(int(c) for c in pal[k] // 2), 1)
    if gt is not None:
        for k in np.unique(gt):
            if k == 0:
                continue
            cs, _ = cv2.findContours((gt == k).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(out, cs, -1, (255, 255, 255), 1)
    return out


def proposals_overlay(frame: Frame, pset: ProposalSet, gt: np.ndarray | None = None) -> np.ndarray:
    img = overlay_image(frame.color, labels_from_proposals(pset), gt)
    for p in pset.proposals:
        x0, y0, x1, y1 = p.box
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 0), 1)
    return img
