"""Stacks split by colour (refined, dot patterns): a sponge on a metal plate, a bottle lying on a wood block.

A stack meets without a depth step, and under a dot pattern the normals blur its crease, so the connect stage
joins the two objects; their colours and their heights over the support still tell them apart
(`split_two_colours`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from services.segmenter.appearance import chromaticity
from services.segmenter.jit import njit
from services.segmenter.relief import MAD_TO_SIGMA

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.planes import Plane

_K3 = np.ones((3, 3), np.uint8)
UP_COS = 0.5  # a support faces up: its normal within 60 deg of the image's up (camera frame: -y)


@njit
def _two_means(c):
    """2-means of (n, 2) points from a split at the mean along their main axis (4 rounds): the part flags."""
    n = c.shape[0]
    m0, m1 = c[:, 0].mean(), c[:, 1].mean()
    sxx = syy = sxy = 0.0
    for i in range(n):
        dx, dy = c[i, 0] - m0, c[i, 1] - m1
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
    # the covariance's main eigenvector, in closed form
    lam = 0.5 * (sxx + syy) + np.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
    ax, ay = (sxy, lam - sxx) if abs(sxy) > 1e-12 else ((1.0, 0.0) if sxx >= syy else (0.0, 1.0))
    part = np.empty(n, np.bool_)
    for i in range(n):
        part[i] = (c[i, 0] - m0) * ax + (c[i, 1] - m1) * ay > 0
    for _ in range(4):
        sa = np.zeros(2)
        sb = np.zeros(2)
        na = nb = 0
        for i in range(n):
            if part[i]:
                sb[0] += c[i, 0]
                sb[1] += c[i, 1]
                nb += 1
            else:
                sa[0] += c[i, 0]
                sa[1] += c[i, 1]
                na += 1
        if na == 0 or nb == 0:
            break
        sa /= na
        sb /= nb
        for i in range(n):
            da = (c[i, 0] - sa[0]) ** 2 + (c[i, 1] - sa[1]) ** 2
            db = (c[i, 0] - sb[0]) ** 2 + (c[i, 1] - sb[1]) ** 2
            part[i] = db < da
    return part


def _heights_over_support(p: np.ndarray, planes: list[Plane]) -> np.ndarray | None:
    """Heights of points `p` (N, 3) over the upward-facing removed plane (normal within 60 deg of the image's up)
    they stand on: the lowest one their median lies above (1 cm of noise allowed); None without one."""
    best, lowest = None, np.inf
    for pl in planes:
        if -pl.normal[1] < UP_COS:
            continue
        hh = p @ pl.normal.astype(np.float32) + np.float32(pl.offset)
        m = float(np.median(hh))
        if -0.01 < m < lowest:
            best, lowest = hh, m
    return best


def split_two_colours(
    lab: np.ndarray,
    n: int,
    rgb: np.ndarray,
    cfg: SegmenterConfig,
    pts: tuple | None = None,
    planes: list | None = None,
) -> tuple[np.ndarray, int]:
    """Split clusters made of two stacked objects of two colours (a sponge on a metal plate, a bottle lying on a
    wood block: a stack meets without a depth step, and under a dot pattern the normals blur its crease). A
    cluster splits when its bright cells' chromaticity falls into two clusters (2-means) at least
    `two_colour_min` apart, each tight (its robust sigma under a quarter of that), each at least
    `two_colour_cells` cells and a fifth of the cluster, each one piece (its largest 4-connected part holds 85%
    of it: a striped can or a checked cloth has two colours in many pieces), and, given the cells' points `pts`
    and the removed `planes`, one part higher over the support than the other by `two_colour_step_m` (a pipe's
    dark outside and light inside are not a stack). Dark cells go with the part around them. Returns the
    labels and the new label count."""
    if cfg.two_colour_min <= 0:
        return lab, n
    h, w = lab.shape
    lf = lab.ravel()
    chroma, bright = chromaticity(rgb.reshape(-1, 3))
    sel = (lf > 0) & bright
    ls = lf[sel]
    cnt = np.bincount(ls, minlength=n)
    m1 = [np.bincount(ls, weights=chroma[sel, c], minlength=n) / np.maximum(cnt, 1) for c in range(2)]
    m2 = [np.bincount(ls, weights=chroma[sel, c] ** 2, minlength=n) / np.maximum(cnt, 1) for c in range(2)]
    spread = np.sqrt(np.maximum(m2[0] - m1[0] ** 2, 0) + np.maximum(m2[1] - m1[1] ** 2, 0))
    # two parts of shares p and 1 - p, d apart: spread >= d sqrt(p (1 - p)) >= 0.4 d for p >= 0.2
    cand = np.flatnonzero((cnt >= 2 * cfg.two_colour_cells) & (spread >= 0.4 * cfg.two_colour_min))
    if not len(cand):
        return lab, n
    out = lab.copy()
    nxt = n
    for k in cand:
        ys, xs = np.nonzero(lab == k)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        win = lab[y0:y1, x0:x1] == k
        flat = (np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None]).ravel()[win.ravel()]
        b = bright[flat]
        c = chroma[flat[b]]
        part = _two_means(c)  # (a loop: numba compiles it, without numba it runs as Python)
        na, nb = int((~part).sum()), int(part.sum())
        if min(na, nb) < max(cfg.two_colour_cells, 0.2 * len(c)):
            continue
        ca, cb = c[~part].mean(0), c[part].mean(0)
        d = float(np.sqrt(((ca - cb) ** 2).sum()))
        if d < cfg.two_colour_min:
            continue
        sa = MAD_TO_SIGMA * np.median(np.sqrt(((c[~part] - ca) ** 2).sum(1)))
        sb = MAD_TO_SIGMA * np.median(np.sqrt(((c[part] - cb) ** 2).sum(1)))
        if max(sa, sb) > d / 4:
            continue
        if pts is not None and planes:  # one part on the other: their heights over the support differ
            h_ab = _heights_over_support(np.stack([q.ravel()[flat[b]] for q in pts], 1), planes)
            if (
                h_ab is not None
                and abs(float(np.median(h_ab[part]) - np.median(h_ab[~part]))) < cfg.two_colour_step_m
            ):
                continue
        img = np.zeros(win.shape, np.uint8)  # 0 off the cluster, 1 part a, 2 part b, 3 dark
        wi = np.flatnonzero(win.ravel())
        v = np.full(len(wi), 3, np.uint8)
        v[np.flatnonzero(b)] = np.where(part, 2, 1)
        img.ravel()[wi] = v
        coherent = True
        for g in (1, 2):
            _, cc, st, _ = cv2.connectedComponentsWithStats((img == g).astype(np.uint8), connectivity=4)
            if st[1:, cv2.CC_STAT_AREA].max() < 0.85 * np.count_nonzero(img == g):
                coherent = False
        if not coherent:
            continue
        for _ in range(3):  # dark cells take the part most of their neighbours are in
            dark = img == 3
            if not dark.any():
                break
            nb_b = cv2.filter2D(
                (img == 2).astype(np.float32), -1, _K3.astype(np.float32), borderType=cv2.BORDER_CONSTANT
            )
            nb_a = cv2.filter2D(
                (img == 1).astype(np.float32), -1, _K3.astype(np.float32), borderType=cv2.BORDER_CONSTANT
            )
            img[dark & (nb_b > nb_a)] = 2
            img[dark & (nb_a >= nb_b) & (nb_a > 0)] = 1
        sub = out[y0:y1, x0:x1]
        sub[img == 2] = nxt
        nxt += 1
    return out, nxt


def warm_up() -> None:
    """Compile (or load from numba's cache) the 2-means kernel on a tiny input."""
    _two_means(np.array([[0.3, 0.3], [0.4, 0.3], [0.3, 0.5]], np.float32))
