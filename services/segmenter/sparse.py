"""Sparse depth (refined): masks over the pixels a dot pattern left without depth.

Cells accept sparse support (cells.py, `min_valid_share`); the pixel stage labels only pixels with depth, so
on a frame with a quarter of its pixels measured the masks would be a sieve. `fill_sparse` gives every
pixel without depth inside a cell whose 3x3 neighbourhood is one cluster that cluster's label, and lets
labels grow `sparse_fill_px` pixels into depth-less pixels at the edges (never over a pixel with depth,
which the pixel stage has settled by its depth). With a colour image and `guided_px` > 0 the labels then
grow that much further, but never into a colour edge (`colour_edges`): an image-guided fill, so that a mask
reaches the object's outline between the dots and stops there.
"""

from __future__ import annotations

import cv2
import numpy as np

from services.segmenter.pixels import fill_empty

_K3 = np.ones((3, 3), np.uint8)


def fill_sparse(
    labels: np.ndarray, valid: np.ndarray, lb: np.ndarray, s: int, grow_px: int,
    color: np.ndarray | None = None, guided_px: int = 0, edge_step: float = 0.0,
) -> np.ndarray:  # fmt: skip
    """`labels` (H, W) uint16 pixel labels, `valid` the pixels with depth, `lb` (h, w) cell labels."""
    h, w = lb.shape
    rows, cols = np.flatnonzero(lb.any(1)), np.flatnonzero(lb.any(0))
    if not len(rows):
        return labels
    if color is None or edge_step <= 0:
        guided_px = 0
    if grow_px + guided_px >= s:
        return _fill(labels, valid, lb, s, grow_px, color, guided_px, edge_step)
    # labelled pixels lie within a cell of a cluster's cells and grow by under a cell: the rest stays
    H, W = labels.shape
    r0, r1 = max(rows[0] - 2, 0), min(rows[-1] + 3, h)
    c0, c1 = max(cols[0] - 2, 0), min(cols[-1] + 3, w)
    win = (slice(r0 * s, r1 * s if r1 < h else H), slice(c0 * s, c1 * s if c1 < w else W))
    out = labels.copy()
    cw = color[win] if guided_px else None
    out[win] = _fill(labels[win], valid[win], lb[r0:r1, c0:c1], s, grow_px, cw, guided_px, edge_step)
    return out


def colour_edges(color: np.ndarray, step: float) -> np.ndarray:
    """Pixels on a colour edge: some channel changes by more than `step` (0-255) within their 3x3."""
    grad = cv2.morphologyEx(color, cv2.MORPH_GRADIENT, _K3)
    return grad.max(-1) > step


def _fill(
    labels: np.ndarray, valid: np.ndarray, lb: np.ndarray, s: int, grow_px: int,
    color: np.ndarray | None = None, guided_px: int = 0, edge_step: float = 0.0,
) -> np.ndarray:  # fmt: skip
    h, w = lb.shape
    uniform = (cv2.erode(lb, _K3) == cv2.dilate(lb, _K3)) & (lb > 0)
    out = labels.copy()
    # (out == 0) & ~valid & (up > 0) take up's label, up the uniform cells' labels resized (INTER_NEAREST)
    fill_empty(out, np.where(uniform, lb, 0).astype(np.uint16), valid[: h * s, : w * s], (w * s, h * s))
    blocked = valid
    for k in range(grow_px + guided_px):
        if k == grow_px:  # the guided steps: not into a colour edge
            blocked = valid | colour_edges(color, edge_step)
        if not fill_empty(out, cv2.dilate(out, _K3), blocked):
            break
    return out
