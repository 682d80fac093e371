"""Colour relief (refined): objects too flat for any height test, taken back from the planes by their colour.

Under a dot pattern a shelf's board or a bin's floor is seen at a grazing angle, and its cells scatter 2-3 mm
around the plane (against 0.2 mm on a wall facing the camera); a cloth or a glove lying on it rises 2-4 mm, so
relief.py's height test cannot tell them from the board. Their colour can: a removed cell whose chromaticity
(r, g) / (r + g + b) lies more than `colour_relief_sigmas` robust sigmas (and `colour_relief_min`) from its
plane's median is not plane. Chromaticity, not intensity: shadows and shading darken a board without changing
its hue. Such cells come back in 8-connected groups of at least `colour_relief_min_cells` cells, less the cells
at the foot of a tall object (the ring around a can's base mixes its colour with the board's). A cell's colour
is its mean, so an object's outline runs through cells that are half board: `trim_to_colour` then unlabels the
pixels of those objects, around such cells, whose own colour is the plane's (colour is dense where a dot
pattern's depth is not, so the mask follows the object's outline between the dots).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from services.segmenter import colour
from services.segmenter.jit import HAVE_NUMBA, njit, njit_inline
from services.segmenter.relief import MAD_TO_SIGMA, MIN_PLANE_CELLS

if TYPE_CHECKING:
    from services.segmenter.cells import Cells
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.planes import Plane

_K3 = np.ones((3, 3), np.uint8)
MIN_CHROMA_SUM = 45.0  # r + g + b below this (a dark cell or pixel): its chromaticity is noise
CHROMA_BINS = 4096  # a plane's colour model from histograms: medians to 1/4096 of the chromaticity range


@dataclass
class Tint:
    cells: np.ndarray  # (h, w) bool: cells taken back by their colour
    plane: np.ndarray  # (h, w) int32: the plane each of them was taken from (-1: none)
    med: np.ndarray  # (P, 2) float32: each plane's median chromaticity (NaN: no model)
    sig: np.ndarray  # (P, 2) float32: its robust sigma


def chromaticity(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """colour.chromaticity with this module's darker floor (single pixels and sparse cells)."""
    return colour.chromaticity(rgb, MIN_CHROMA_SUM)


def _unlike(c: np.ndarray, med: np.ndarray, sigma: np.ndarray, cfg: SegmenterConfig) -> np.ndarray:
    dev = np.abs(c - med)
    far = np.sqrt((dev**2).sum(-1)) > np.float32(cfg.colour_relief_min)
    return far & ((dev / sigma).max(-1) > np.float32(cfg.colour_relief_sigmas))


def _models(
    rgb: np.ndarray, gi: np.ndarray, k: np.ndarray, n_planes: int, compiled: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Per plane the median chromaticity of its bright removed cells and a robust sigma (MAD), (P, 2) each (NaN:
    too few cells), from a histogram of CHROMA_BINS bins per channel: one pass, no sort of 10^4 cells."""
    hist = np.zeros((n_planes, 2, CHROMA_BINS), np.int64)
    if compiled and HAVE_NUMBA:
        _hist_kernel(rgb, gi, k, np.float32(MIN_CHROMA_SUM), hist)
    else:
        chroma, bright = chromaticity(rgb[gi])
        q = np.minimum((chroma[bright] * np.float32(CHROMA_BINS)).astype(np.int64), CHROMA_BINS - 1)
        for c in range(2):
            hist[:, c] = np.bincount(
                k[bright] * CHROMA_BINS + q[:, c], minlength=n_planes * CHROMA_BINS
            ).reshape(n_planes, CHROMA_BINS)
    half = (hist[:, 0].sum(-1) + 1) // 2  # (P,): half of each plane's bright cells
    bmed, bmad = np.zeros((n_planes, 2), np.int64), np.zeros((n_planes, 2), np.int64)
    if compiled and HAVE_NUMBA:
        _hist_stats_kernel(hist, half, bmed, bmad)
    else:
        offsets = np.arange(CHROMA_BINS)
        for j, c in np.ndindex(n_planes, 2):
            h = hist[j, c]
            bmed[j, c] = np.searchsorted(np.cumsum(h), half[j])
            dist = np.bincount(np.abs(offsets - bmed[j, c]), weights=h, minlength=CHROMA_BINS)
            bmad[j, c] = np.searchsorted(np.cumsum(dist), half[j])
    few = hist[:, 0].sum(-1) < MIN_PLANE_CELLS
    med = ((bmed + 0.5) / CHROMA_BINS).astype(np.float32)
    sig = np.maximum(MAD_TO_SIGMA * bmad / CHROMA_BINS, 1e-4).astype(np.float32)
    med[few], sig[few] = np.nan, np.nan
    return med, sig


@njit
def _hist_stats_kernel(hist, half, bmed, bmad):
    """`_models`' median bin and median distance from it (in bins) per plane and channel."""
    bins = hist.shape[2]
    for j in range(hist.shape[0]):
        for c in range(2):
            acc, b = 0, 0
            while b < bins - 1 and acc + hist[j, c, b] < half[j]:
                acc += hist[j, c, b]
                b += 1
            bmed[j, c] = b
            acc, d = hist[j, c, b], 0
            while acc < half[j] and d < bins:
                d += 1
                if b + d < bins:
                    acc += hist[j, c, b + d]
                if b - d >= 0:
                    acc += hist[j, c, b - d]
            bmad[j, c] = d


@njit
def _hist_kernel(rgb, gi, k, min_sum, hist):
    """`_models`' histogram: per plane and channel, the bright cells' chromaticity bins."""
    bins = hist.shape[2]
    for i in range(gi.shape[0]):
        r, g, b = rgb[gi[i], 0], rgb[gi[i], 1], rgb[gi[i], 2]
        total = r + g + b
        if not total >= min_sum:
            continue
        den = max(total, np.float32(1.0))
        hist[k[i], 0, min(np.int64(r / den * np.float32(bins)), bins - 1)] += 1
        hist[k[i], 1, min(np.int64(g / den * np.float32(bins)), bins - 1)] += 1


def _candidates(rgb, gi, k, med, sig, cfg: SegmenterConfig) -> np.ndarray:
    """Removed cells unlike their own plane's colour and unlike every other plane's (the room's floor seen
    past a bin's)."""
    chroma, bright = chromaticity(rgb[gi])
    cand = np.zeros(len(gi), bool)
    for j in np.flatnonzero(~np.isnan(med[:, 0])):
        sel = np.flatnonzero((k == j) & bright)
        far = _unlike(chroma[sel], med[j], sig[j], cfg)
        for o in np.flatnonzero(~np.isnan(med[:, 0])):
            if o != j:
                far[far] &= _unlike(chroma[sel[far]], med[o], sig[o], cfg)
        cand[sel[far]] = True
    return cand


@njit_inline
def _unlike_one(cr, cg, med, sig, o, lo_min, lo_sigmas):
    dr, dg = abs(cr - med[o, 0]), abs(cg - med[o, 1])
    return np.sqrt(dr * dr + dg * dg) > lo_min and max(dr / sig[o, 0], dg / sig[o, 1]) > lo_sigmas


@njit
def _candidates_kernel(rgb, gi, k, med, sig, lo_min, lo_sigmas, min_sum, cand):
    """`_candidates` in one pass (float32 as numpy's)."""
    for i in range(gi.shape[0]):
        cand[i] = False
        j = k[i]
        r, g, b = rgb[gi[i], 0], rgb[gi[i], 1], rgb[gi[i], 2]
        total = r + g + b
        if np.isnan(med[j, 0]) or not total >= min_sum:
            continue
        den = max(total, np.float32(1.0))
        cr, cg = r / den, g / den
        if not _unlike_one(cr, cg, med, sig, j, lo_min, lo_sigmas):
            continue
        hit = True
        for o in range(med.shape[0]):
            if o != j and not np.isnan(med[o, 0]) and not _unlike_one(cr, cg, med, sig, o, lo_min, lo_sigmas):
                hit = False
                break
        cand[i] = hit
    return cand


def _feet(cand, gi, k, p_ok, idx_ok, on_plane, planes, shape, cfg: SegmenterConfig) -> np.ndarray:
    """The candidates next to a standing cell (not removed, more than relief_tall_m above the candidate's
    plane): the ring around a can's base mixes its colour with the board's."""
    h, w = shape
    nrm = np.array([p.normal for p in planes], np.float32)
    off = np.array([p.offset for p in planes], np.float32)
    rest = np.flatnonzero(~on_plane)
    hr = p_ok[rest] @ nrm.T + off
    foot = np.zeros(len(gi), bool)
    for j in np.unique(k[cand]):
        standing = np.zeros(h * w, np.uint8)
        standing[idx_ok[rest[hr[:, j] > cfg.relief_tall_m]]] = 1
        near = cv2.dilate(standing.reshape(h, w), _K3).ravel() > 0
        sel = cand & (k == j)
        foot[sel] = near[gi[sel]]
    return foot


@njit
def _feet_kernel(cand, gi, k, p_ok, row_of, on_plane, nrm, off, tall, h, w, foot):
    """`_feet` over the 3x3 neighbours of each candidate (`row_of`: the p_ok row of each grid cell, -1)."""
    for i in range(gi.shape[0]):
        foot[i] = False
        if not cand[i]:
            continue
        y, x, j = gi[i] // w, gi[i] % w, k[i]
        for yy in range(max(y - 1, 0), min(y + 2, h)):
            for xx in range(max(x - 1, 0), min(x + 2, w)):
                r = row_of[yy * w + xx]
                if r >= 0 and not on_plane[r]:
                    d = p_ok[r, 0] * nrm[j, 0] + p_ok[r, 1] * nrm[j, 1] + p_ok[r, 2] * nrm[j, 2] + off[j]
                    if d > tall:
                        foot[i] = True
    return foot


def colour_relief_cells(
    cells: Cells,
    p_ok: np.ndarray,
    idx_ok: np.ndarray,
    plane_id: np.ndarray,
    planes: list[Plane],
    taken: np.ndarray | None,
    cfg: SegmenterConfig,
) -> Tint:
    """Removed cells (not already `taken` back) whose colour is not their plane's, in groups (module doc).

    `p_ok` (N, 3) are the usable cells' centres at flat grid indices `idx_ok`; `plane_id` (N,) the plane that
    removed each cell (-1: none)."""
    h, w = cells.shape
    nan = np.full((len(planes), 2), np.nan, np.float32)
    none = Tint(np.zeros((h, w), bool), np.full((h, w), -1, np.int32), nan, nan)
    if cfg.colour_relief_sigmas <= 0 or not planes or cells.rgb is None:
        return none
    on_plane = plane_id >= 0
    rows = np.flatnonzero(on_plane)
    gi = idx_ok[rows]
    if taken is not None:
        keep = ~taken.ravel()[gi]
        rows, gi = rows[keep], gi[keep]
    k = plane_id[rows]  # (not the closest plane: a bin's floor lies 1-2 cm above the room's, parallel)
    rgb = np.ascontiguousarray(cells.rgb.reshape(-1, 3), np.float32)
    fast = cfg.compiled and HAVE_NUMBA
    med, sig = _models(rgb, gi, k, len(planes), fast)
    if fast:
        cand = _candidates_kernel(rgb, gi, k, med, sig, np.float32(cfg.colour_relief_min),
                                  np.float32(cfg.colour_relief_sigmas), np.float32(MIN_CHROMA_SUM),
                                  np.empty(len(gi), bool))  # fmt: skip
    else:
        cand = _candidates(rgb, gi, k, med, sig, cfg)
    none = Tint(none.cells, none.plane, med, sig)  # (no cells, but the models: trim_to_colour's)
    if not cand.any():
        return none
    if fast:
        row_of = np.full(h * w, -1, np.int64)
        row_of[idx_ok] = np.arange(len(idx_ok))
        nrm = np.array([p.normal for p in planes], np.float32)
        off = np.array([p.offset for p in planes], np.float32)
        foot = _feet_kernel(cand, gi, k, np.ascontiguousarray(p_ok, np.float32), row_of, on_plane, nrm, off,
                            np.float32(cfg.relief_tall_m), h, w, np.empty(len(gi), bool))  # fmt: skip
    else:
        foot = _feet(cand, gi, k, p_ok, idx_ok, on_plane, planes, (h, w), cfg)
    img = np.zeros(h * w, np.uint8)
    img[gi[cand & ~foot]] = 1
    n, lab, stats, _ = cv2.connectedComponentsWithStats(img.reshape(h, w), connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= cfg.colour_relief_min_cells
    big[0] = False
    if not big.any():
        return none
    plane = np.full(h * w, -1, np.int32)
    plane[gi] = k
    plane = plane.reshape(h, w)
    # an object lies on its plane: the plane's own cells (of its colour) border it, where a patch of another
    # surface (a wall's corner past the table, the room beyond a board's edge) has other things around it
    own = np.zeros(h * w, bool)
    own[gi[~cand]] = True
    own = own.reshape(h, w)
    for g in np.flatnonzero(big):
        x, y, bw, bh = stats[g, :4]
        y0, y1, x0, x1 = max(y - 2, 0), min(y + bh + 2, h), max(x - 2, 0), min(x + bw + 2, w)
        m = (lab[y0:y1, x0:x1] == g).astype(np.uint8)
        ring = (cv2.dilate(m, _K3, iterations=2) > 0) & (m == 0)
        j = np.bincount(plane[y0:y1, x0:x1][m > 0] + 1).argmax() - 1
        on = own[y0:y1, x0:x1] & (plane[y0:y1, x0:x1] == j)
        if np.count_nonzero(ring & on) < cfg.colour_relief_ring * np.count_nonzero(ring):
            big[g] = False
    out = big[lab]
    return Tint(out, np.where(out, plane, -1), med, sig)


def trim_to_colour(
    labels: np.ndarray,
    color: np.ndarray,
    lb: np.ndarray,
    tint: Tint,
    s: int,
    cfg: SegmenterConfig,
    removed: np.ndarray | None = None,
) -> np.ndarray:
    """Unlabel the pixels of the clusters holding colour-relief cells that, within a cell of those cells, have
    their plane's colour: the board between a cloth's edge and its outline cells' borders. Under a dot pattern
    (`removed`: (h, w) int32, the plane that removed each cell, -1 none) every cluster's pixels within a cell
    of a removed cell: a mask there follows the dots, a cell past the object's outline. `labels` (H, W) pixel
    labels, `color` (H, W, 3), `lb` (h, w) cell labels, `s` the cell side; changed in place."""
    if removed is not None:
        objs, around = np.unique(lb), removed
    else:
        objs, around = np.unique(lb[tint.cells]), tint.plane
    objs = objs[objs > 0]
    if not len(objs) or np.isnan(tint.med[:, 0]).all():
        return labels
    # each cell around such a cell takes its plane (the largest index around: planes rarely meet)
    plane = cv2.dilate((around + 1).astype(np.uint8), _K3).astype(np.int32) - 1
    # (a label's pixels lie within a cell of its cells: only there is there anything to trim)
    plane[cv2.dilate(np.isin(lb, objs).astype(np.uint8), _K3) == 0] = -1
    ii, jj = np.nonzero(plane >= 0)
    if not len(ii):
        return labels
    r0, r1 = ii.min() * s, min((ii.max() + 1) * s, labels.shape[0])
    c0, c1 = jj.min() * s, min((jj.max() + 1) * s, labels.shape[1])
    trim_min = np.float32(cfg.colour_trim_min)
    if cfg.compiled and HAVE_NUMBA:
        is_obj = np.zeros(int(objs.max()) + 1, bool)
        is_obj[objs] = True
        _trim_kernel(labels, color, plane, s, is_obj, tint.med, trim_min, np.float32(MIN_CHROMA_SUM))
        return labels
    win = (slice(r0, r1), slice(c0, c1))
    pl = np.repeat(np.repeat(plane, s, 0), s, 1)[win]
    lab = labels[win]
    mine = np.isin(lab, objs) & (pl >= 0)
    if not mine.any():
        return labels
    chroma, bright = chromaticity(color[win][mine])
    med = tint.med[pl[mine]]
    # (a pixel's own noise and texture are not a cell mean's: only the distance counts)
    like = np.sqrt(((chroma - med) ** 2).sum(-1)) <= trim_min  # (False where the plane has no model: NaN)
    drop = np.zeros(lab.shape, bool)
    drop[mine] = like & bright
    lab[drop] = 0
    return labels


@njit
def _trim_kernel(labels, color, plane, s, is_obj, med, trim_min, min_sum):
    """`trim_to_colour`'s pixel pass over the cells that have a plane."""
    h, w = plane.shape
    for cy in range(h):
        for cx in range(w):
            j = plane[cy, cx]
            if j < 0 or np.isnan(med[j, 0]):
                continue
            for y in range(cy * s, min((cy + 1) * s, labels.shape[0])):
                for x in range(cx * s, min((cx + 1) * s, labels.shape[1])):
                    v = labels[y, x]
                    if v == 0 or v >= is_obj.shape[0] or not is_obj[v]:
                        continue
                    r, g, b = (
                        np.float32(color[y, x, 0]),
                        np.float32(color[y, x, 1]),
                        np.float32(color[y, x, 2]),
                    )
                    total = r + g + b
                    if not total >= min_sum:
                        continue
                    den = max(total, np.float32(1.0))
                    dr, dg = r / den - med[j, 0], g / den - med[j, 1]
                    if np.sqrt(dr * dr + dg * dg) <= trim_min:
                        labels[y, x] = 0


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels on a tiny input."""
    if not HAVE_NUMBA:
        return
    rgb, gi, k = np.full((4, 3), 80, np.float32), np.arange(4), np.zeros(4, np.int32)  # (plane ids: int32)
    med = sig = np.full((1, 2), 0.3, np.float32)
    f, one = np.float32(0.05), np.float32(1)
    hist = np.zeros((1, 2, 8), np.int64)
    _hist_kernel(rgb, gi, k, f, hist)
    _hist_stats_kernel(hist, np.ones(1, np.int64), np.zeros((1, 2), np.int64), np.zeros((1, 2), np.int64))
    cand = _candidates_kernel(rgb, gi, k, med, sig, f, one, f, np.empty(4, bool))
    pts = np.zeros((4, 3), np.float32)
    _feet_kernel(
        cand, gi, k, pts, np.arange(4), cand, med[:, :1].repeat(3, 1), med[0, :1], f, 2, 2, cand.copy()
    )
    lab = np.ones((2, 2), np.uint16)
    _trim_kernel(
        lab, np.zeros((2, 2, 3), np.uint8), np.zeros((1, 1), np.int32), 2, np.ones(2, bool), med, f, f
    )
