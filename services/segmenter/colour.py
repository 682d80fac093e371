"""Colour cuts (refined): split where depth cannot. A glove lying on a cloth, a cloth on a bin's floor, a can
on a bundle of sticks meet without a depth step and often without a crease the normals see; their colours
differ. `colour_cuts` removes the cell links across which the chromaticity (colour without brightness, so a
shadow or a shaded side does not count) changes by more than `colour_split` both between the two cells and
between the cells one further out on either side (k-1 and k+2: an edge, not a speck of texture). Links between
cells too dark to have a reliable colour are kept. Fragments a cut leaves merge back into their neighbour
(fragments.merge_fragments), so a label or a stripe on an object only splits it where the pieces are large."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig

DARK = 40.0  # below this mean channel value (0-255) a cell's chromaticity is noise


def chromaticity(rgb: np.ndarray, min_sum: float = 3 * DARK) -> tuple[np.ndarray, np.ndarray]:
    """(..., 2) float32 (r, g) / (r + g + b), and (...,) bool: r + g + b >= `min_sum`, bright enough for the
    chromaticity to mean something."""
    c = rgb.astype(np.float32)
    total = c.sum(-1)
    return c[..., :2] / np.maximum(total, 1)[..., None], total >= min_sum


def _cut(chroma: np.ndarray, bright: np.ndarray, axis: int, lim2: float) -> np.ndarray:
    """Edges (k, k+1) along `axis` whose chromaticity step exceeds the limit on both spans."""
    n = chroma.shape[axis] - 1
    take = lambda a, lo, hi: np.take(a, np.arange(lo, hi), axis=axis)  # noqa: E731
    a, b = take(chroma, 0, n), take(chroma, 1, n + 1)
    ok = take(bright, 0, n) & take(bright, 1, n + 1)
    cut = ok & (((a - b) ** 2).sum(-1) > lim2)
    # the outer span: k-1 and k+2 (edges at the grid's border keep the inner test only)
    fa, fb = take(chroma, 0, n - 2), take(chroma, 3, n + 1)
    fok = take(bright, 0, n - 2) & take(bright, 3, n + 1)
    outer = ~fok | (((fa - fb) ** 2).sum(-1) > lim2)
    idx = [slice(None), slice(None)]
    idx[axis] = slice(1, n - 1)
    cut[tuple(idx)] &= outer
    return cut


def colour_cuts(rgb: np.ndarray | None, eh: np.ndarray, ev: np.ndarray, cfg: SegmenterConfig) -> tuple:
    """(eh, ev) without the links across a colour edge; unchanged when `colour_split` is 0."""
    if rgb is None or cfg.colour_split <= 0 or min(rgb.shape[:2]) < 4:
        return eh, ev
    chroma, bright = chromaticity(rgb)
    lim2 = np.float32(cfg.colour_split**2)
    return eh & ~_cut(chroma, bright, 1, lim2), ev & ~_cut(chroma, bright, 0, lim2)
