"""Stage 5, grow: clusters from the connectable cell pairs, then cluster-level rules.

`grow` takes the connected components of the cell graph (OpenCV on a (2h-1, 2w-1) node/edge image: exactly the
components of the graph); `fragments.merge_fragments` (refined) merges small pieces into a touching neighbour;
`size_filter` and `support_filter` (refined) decide which clusters stay; `rank` numbers the kept ones by size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from services.segmenter.jit import HAVE_NUMBA, njit

if TYPE_CHECKING:
    from services.segmenter.cells import Cells
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.planes import Plane

_AH, _BH = (slice(None), slice(None, -1)), (slice(None), slice(1, None))  # horizontal pairs (k, k+1)
_AV, _BV = (slice(None, -1), slice(None)), (slice(1, None), slice(None))  # vertical pairs


@dataclass
class Clusters:
    lab: np.ndarray  # (h, w) int32 cluster of every cell (0 = none)
    n: int  # label count including 0
    sizes: np.ndarray  # (n,) pixels with depth per cluster (sizes[0] = 0)
    weights: np.ndarray  # (h * w,) pixels with depth per cell


def _find(parent, k):
    while parent[k] != k:
        parent[k] = parent[parent[k]]  # (path halving)
        k = parent[k]
    return k


def _components_kernel(active, eh, ev, lab):
    """`_components` by union-find on the cell grid, numbered as OpenCV numbers the node/edge image: in the
    raster order of each component's first cell (a component's first pixel there is always a node)."""
    h, w = active.shape
    parent = np.arange(h * w)
    for i in range(h):
        for j in range(w):
            if not active[i, j]:
                continue
            k = i * w + j
            for nb, linked in ((k + 1, j + 1 < w and eh[i, min(j, w - 2)]), (k + w, i + 1 < h and ev[min(i, h - 2), j])):  # fmt: skip
                if linked:
                    a, b = _find(parent, k), _find(parent, nb)
                    if a != b:
                        parent[max(a, b)] = min(a, b)
    root_lab = np.zeros(h * w, np.int32)
    n = 1
    for i in range(h):
        for j in range(w):
            lab[i, j] = 0
            if active[i, j]:
                r = _find(parent, i * w + j)
                if root_lab[r] == 0:
                    root_lab[r] = n
                    n += 1
                lab[i, j] = root_lab[r]
    return n


_find = njit(_find)
_components_kernel = njit(_components_kernel)


def _components(
    active: np.ndarray, eh: np.ndarray, ev: np.ndarray, compiled: bool = False
) -> tuple[np.ndarray, int]:
    """Connected components of the block graph, via a node/edge image and OpenCV's 4-connected labelling
    (compiled: the same labels by union-find, without the image; checked against OpenCV in the tests)."""
    h, w = active.shape
    if compiled and HAVE_NUMBA:
        lab = np.empty((h, w), np.int32)
        return lab, int(_components_kernel(active, eh, ev, lab))
    grid = np.zeros((2 * h - 1, 2 * w - 1), np.uint8)
    grid[::2, ::2] = active
    grid[::2, 1::2] = eh
    grid[1::2, ::2] = ev
    n, lab = cv2.connectedComponents(grid, connectivity=4, ltype=cv2.CV_32S)
    return lab[::2, ::2].copy(), int(n)


def _sizes_kernel(lab, weights, n):
    """np.bincount(lab, weights, minlength=n): the weights as doubles, added in index order (the same sums)."""
    out = np.zeros(n)
    for i in range(lab.size):
        out[lab[i]] += np.float64(weights[i])
    return out


_sizes_kernel = njit(_sizes_kernel)


def _sizes(lab: np.ndarray, weights: np.ndarray, n: int, compiled: bool = False) -> np.ndarray:
    if compiled and HAVE_NUMBA:  # (bincount converts both arrays first: ~0.1 ms a call on the cell grid)
        sizes = _sizes_kernel(lab.ravel(), weights, n)
    else:
        sizes = np.bincount(lab.ravel(), weights=weights, minlength=n)
    sizes[0] = 0
    return sizes


def grow(
    cells: Cells, active: np.ndarray, eh: np.ndarray, ev: np.ndarray, compiled: bool = False
) -> Clusters:
    """Connected components of the active cells over the connectable pairs between two active cells."""
    lab, n = _components(active, eh & active[_AH] & active[_BH], ev & active[_AV] & active[_BV], compiled)
    lab[~active] = 0
    weights = (cells.share * (cells.s * cells.s)).ravel()
    return Clusters(lab, n, _sizes(lab, weights, n, compiled), weights)


def _ranges_kernel(lab, sel, px, py, pz, lo, hi):
    """np.minimum.at / np.maximum.at of the selected cells' x, y, z into lo / hi (n, 3), by cluster."""
    for i in range(lab.shape[0]):
        if sel[i]:
            c = lab[i]
            lo[c, 0], hi[c, 0] = min(lo[c, 0], px[i]), max(hi[c, 0], px[i])
            lo[c, 1], hi[c, 1] = min(lo[c, 1], py[i]), max(hi[c, 1], py[i])
            lo[c, 2], hi[c, 2] = min(lo[c, 2], pz[i]), max(hi[c, 2], pz[i])


_ranges_kernel = njit(_ranges_kernel)


def _ranges(lab: np.ndarray, pts: tuple, n: int, sel: np.ndarray, compiled: bool) -> np.ndarray:
    """(3, n) float32: the side of every cluster's axis-aligned box over its selected cells' centres along
    x, y and z (-inf for a cluster without such cells); `sel` flat over the grid."""
    if compiled and HAVE_NUMBA and all(c.dtype == np.float32 for c in pts):
        lo, hi = np.full((n, 3), np.inf, np.float32), np.full((n, 3), -np.inf, np.float32)
        _ranges_kernel(lab.ravel(), sel, *(c.ravel() for c in pts), lo, hi)
        return (hi - lo).T
    ls = lab.ravel()[sel]
    out = []
    for c in pts:
        v = c.ravel()[sel]
        lo = np.full(n, np.inf, np.float32)
        hi = np.full(n, -np.inf, np.float32)
        np.minimum.at(lo, ls, v)
        np.maximum.at(hi, ls, v)
        out.append(hi - lo)
    return np.array(out)


def _extent(lab: np.ndarray, pts: tuple, n: int, sel: np.ndarray, compiled: bool = False) -> np.ndarray:
    """Largest side of every cluster's axis-aligned box over its cell centres."""
    ext = np.zeros(n, np.float32)
    for side in _ranges(lab, pts, n, sel, compiled):
        ext = np.maximum(ext, np.where(np.isfinite(side), side, 0))
    return ext


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the covariance entries, in the numpy code's order


def _moments_kernel(rows, ls, px, py, pz, n):
    """Per cluster over the selected cells (`rows` into the flat grid, `ls` their labels): the count, the sums of x,
    y, z and of their products in _PAIRS order, as float64 (np.bincount's sums of the float64 values)."""
    count = np.zeros(n, np.int64)
    s1 = np.zeros((3, n))
    s2 = np.zeros((6, n))
    for k in range(rows.shape[0]):
        i, c = rows[k], ls[k]
        x, y, z = np.float64(px[i]), np.float64(py[i]), np.float64(pz[i])
        count[c] += 1
        s1[0, c] += x
        s1[1, c] += y
        s1[2, c] += z
        s2[0, c] += x * x
        s2[1, c] += x * y
        s2[2, c] += x * z
        s2[3, c] += y * y
        s2[4, c] += y * z
        s2[5, c] += z * z
    return count, s1, s2


def _heights_kernel(rows, ls, px, py, pz, normal, offset, n):
    """Per cluster over the selected cells: the sum of their float64 heights over a plane (x n0 + y n1 +
    z n2 + offset, left to right) and the least of those heights as float32."""
    total = np.zeros(n)
    low = np.full(n, np.inf, np.float32)
    for k in range(rows.shape[0]):
        i, c = rows[k], ls[k]
        h = (
            np.float64(px[i]) * normal[0]
            + np.float64(py[i]) * normal[1]
            + np.float64(pz[i]) * normal[2]
            + offset
        )
        total[c] += h
        low[c] = min(low[c], np.float32(h))
    return total, low


_moments_kernel = njit(_moments_kernel)
_heights_kernel = njit(_heights_kernel)


@dataclass
class Kept:
    keep: np.ndarray  # (n,) bool: clusters that pass the filters so far
    sel: np.ndarray  # (h * w,) bool: cells of the clusters within the size limits
    ls: np.ndarray  # their cluster labels


def size_filter(cl: Clusters, cells: Cells, fx: float, cfg: SegmenterConfig) -> Kept:
    """Size limits: pixel count and physical extent (largest side of the box over the cell centres)."""
    n, sizes, pts, s = cl.n, cl.sizes, cells.pts, cells.s
    keep = (sizes >= cfg.min_cluster_points) & (sizes <= cfg.max_cluster_points)
    keep[0] = False
    lf = cl.lab.ravel()
    sel = keep[lf]
    ls = lf[sel]
    ext = np.zeros(n, np.float32)
    for side in _ranges(cl.lab, pts, n, sel, cfg.compiled):
        ext = np.maximum(ext, np.where(keep, side, 0))
    zmean = np.bincount(ls, weights=pts[2].ravel()[sel], minlength=n) / np.maximum(
        np.bincount(ls, minlength=n), 1
    )
    ext = ext + s * zmean / fx  # cell centres span one cell less than the object
    keep &= (ext >= cfg.min_extent_m) & (ext <= cfg.max_extent_m)
    return Kept(keep, sel, ls)


def support_filter(kept: Kept, n: int, cells: Cells, planes: list[Plane], cfg: SegmenterConfig) -> Kept:
    """Objects stand on the support plane: drop clusters mostly below it (the table's edge and legs, the
    floor around it) and clusters that never come near it (a wall far behind). The support plane is the
    removed plane that the most clusters touch (within `support_touch_m`; ties: the most cluster pixels on
    it, then the larger plane): the table, a bin's floor, a shelf's board, rather than a large wall or the
    front of a cabinet."""
    if not planes:
        return kept
    ls = kept.ls
    jit = cfg.compiled and HAVE_NUMBA and all(p.normal.dtype == np.float64 for p in planes)
    flat, rows = tuple(p.ravel() for p in cells.pts), np.flatnonzero(kept.sel)
    if not jit:
        c = [x[kept.sel] for x in flat]  # (elementwise below: the same heights as over the grid)
    counts = np.maximum(np.bincount(ls, minlength=n), 1)
    best, best_score = None, None
    for sup in sorted(planes, key=lambda p: -p.inliers):
        if jit:  # (the float64 heights' bincount and their float32 minimum, in the same order)
            sum_h, low = _heights_kernel(rows, ls, *flat, sup.normal.astype(np.float64), float(sup.offset), n)
            mean_h = sum_h / counts
        else:
            hs = c[0] * sup.normal[0] + c[1] * sup.normal[1] + c[2] * sup.normal[2] + sup.offset
            mean_h = np.bincount(ls, weights=hs, minlength=n) / counts
            low = np.full(n, np.inf, np.float32)
            np.minimum.at(low, ls, hs.astype(np.float32))
        ok = kept.keep & (mean_h > 0) & (low < cfg.support_max_gap_m)
        # clusters that stand on it first (objects stand on a floor or a board, few touch a wall), then
        # pixels: a long strip below a board near a side wall must not make the wall the support, nor the
        # crease cells along a wall (touching it but hardly rising from it) outvote the objects on a board
        stand = ok & (low < cfg.support_touch_m) & (mean_h - low > cfg.support_rise_m)
        score = (int(np.count_nonzero(stand)), float(counts[ok].sum()))
        if best_score is None or score > best_score:
            best, best_score = ok, score
    return Kept(best, kept.sel, ls)


def stripe_filter(kept: Kept, n: int, cells: Cells, cfg: SegmenterConfig) -> Kept:
    """Under a dot pattern, drop stripes: clusters at most `stripe_width_cells` cells wide on average (their
    cell count over their length on the grid) and at least `stripe_min_cells` long. A surface seen at a
    grazing angle (a shelf's board, the underside of the shelf above) and the crease where two walls meet
    fall apart in rows of cells there, each one cell tall; objects are wider than two cells (~2 cm)."""
    if not cells.dots or cfg.stripe_width_cells <= 0 or len(kept.ls) == 0:
        return kept
    ls = kept.ls
    idx = np.flatnonzero(kept.sel)
    r, c = np.divmod(idx, cells.shape[1])
    cnt = np.maximum(np.bincount(ls, minlength=n), 1)
    mr, mc = (np.bincount(ls, weights=x.astype(np.float64), minlength=n) / cnt for x in (r, c))
    vrr = np.bincount(ls, weights=(r - mr[ls]) ** 2, minlength=n) / cnt
    vcc = np.bincount(ls, weights=(c - mc[ls]) ** 2, minlength=n) / cnt
    vrc = np.bincount(ls, weights=(r - mr[ls]) * (c - mc[ls]), minlength=n) / cnt
    lam = (vrr + vcc) / 2 + np.sqrt(((vrr - vcc) / 2) ** 2 + vrc**2)  # the larger eigenvalue
    length = np.sqrt(12 * lam) + 1  # a uniform run of L cells has variance (L^2 - 1) / 12
    stripe = (length >= cfg.stripe_min_cells) & (cnt < cfg.stripe_width_cells * length)
    return Kept(kept.keep & ~stripe, kept.sel, ls)


def remnant_filter(
    kept: Kept,
    n: int,
    cells: Cells,
    planes: list[Plane],
    cfg: SegmenterConfig,
    relief: np.ndarray | None = None,
) -> Kept:
    """Under a dot pattern, drop what is left of the removed planes: clusters lying in one (their cells' mean
    distance to it under `plane_distance_m`, and their spread under `remnant_spread` times that), and the
    creases where two of them meet (a bin's corners, the seam of a wall and its floor), whose cells are nearly
    all within `remnant_spread` x `plane_distance_m` of a removed plane, a share `remnant_corner_share` of
    them by each of two planes. The RANSAC inliers miss them, their normals being bent or their cells noisy.
    Clusters mostly of `relief` cells (taken back from the planes: relief.py) are objects lying on them."""
    if not cells.dots or not planes or cfg.remnant_spread <= 0 or len(kept.ls) == 0:
        return kept
    ls, sel = kept.ls, kept.sel
    cnt = np.maximum(np.bincount(ls, minlength=n), 1)
    near_lim = cfg.remnant_spread * cfg.plane_distance_m
    c = [p.ravel()[sel] for p in cells.pts]
    near_any = np.zeros(len(ls), bool)
    on = np.zeros(n, bool)
    near_counts = []

    def height(pl: Plane) -> np.ndarray:
        h = (
            c[0] * np.float32(pl.normal[0])
            + c[1] * np.float32(pl.normal[1])
            + c[2] * np.float32(pl.normal[2])
        )
        return h + np.float32(pl.offset)

    heights = [height(pl) for pl in planes]
    for pl, h in zip(planes, heights, strict=True):
        if pl.under:  # standing on a plane this one lies under (faces.release_over): not its remnant
            h = h.copy()
            for k in pl.under:
                h[heights[k] > cfg.over_release_m] = np.float32(1.0)
        mean = np.bincount(ls, weights=h, minlength=n) / cnt
        rms = np.sqrt(np.bincount(ls, weights=h * h, minlength=n) / cnt)
        on |= (np.abs(mean) < cfg.plane_distance_m) & (rms < near_lim)
        near = np.abs(h) < near_lim
        near_any |= near
        near_counts.append(np.bincount(ls[near], minlength=n))
    share_any = np.bincount(ls[near_any], minlength=n) / cnt
    crease = np.zeros(n, bool)
    if len(planes) >= 2:
        by_plane = np.sort(np.stack(near_counts), axis=0) / cnt  # ascending over planes
        crease = (share_any >= 1 - cfg.remnant_corner_share / 2) & (by_plane[-2] >= cfg.remnant_corner_share)
    drop = on | crease
    if relief is not None:
        drop &= np.bincount(ls, weights=relief.ravel()[sel], minlength=n) < cfg.relief_keep_share * cnt
    return Kept(kept.keep & ~drop, kept.sel, ls)


def flat_support_filter(
    kept: Kept, n: int, cells: Cells, cfg: SegmenterConfig, planes: list[Plane] | None = None
) -> Kept:
    """Drop clusters that are one wide flat plate: a wall, a board or a floor patch too small (or with too
    much behind it) for the plane stage. Such a cluster's cell centres scatter less than
    `support_flat_rms_m` off their best plane while it spans at least `support_min_extent_m` one way and
    `support_min_width_m` the other (a uniform plate of side L has standard deviation L / sqrt(12));
    books, boxes and plates are smaller, curved and crumpled things are not flat. Strips at least
    `support_min_extent_m` long and under `support_strip_width_m` wide go too (rims, board edges). A plate
    or strip lying on a parallel removed plane (`support_layer_m`, as planes.py's layers) stays: a cloth
    spread on the table, a chain stretched out on it."""
    if cfg.support_flat_rms_m <= 0:
        return kept
    ls = kept.ls
    if len(ls) == 0:
        return kept
    if cfg.compiled and HAVE_NUMBA:  # (the bincounts' sums, in the same order)
        count, s1, s2 = _moments_kernel(np.flatnonzero(kept.sel), ls, *(p.ravel() for p in cells.pts), n)
        cnt = np.maximum(count, 1)
        mu = [s1[k] / cnt for k in range(3)]
        sums = {ab: s2[i] for i, ab in enumerate(_PAIRS)}
    else:
        c = [p.ravel()[kept.sel].astype(np.float64) for p in cells.pts]
        cnt = np.maximum(np.bincount(ls, minlength=n), 1)
        mu = [np.bincount(ls, weights=x, minlength=n) / cnt for x in c]
        sums = {(a, b): np.bincount(ls, weights=c[a] * c[b], minlength=n) for a, b in _PAIRS}
    cov = np.empty((n, 3, 3))
    for a, b in _PAIRS:
        cov[:, a, b] = cov[:, b, a] = sums[a, b] / cnt - mu[a] * mu[b]
    # only the kept clusters' shapes matter (the result is kept.keep & ~flat), and LAPACK solves every 3x3
    # matrix on its own: the same eigenpairs as over all n labels, most of them single-cell fragments
    idx = np.flatnonzero(kept.keep)
    evals, evecs = np.zeros((n, 3)), np.zeros((n, 3, 3))
    evals[idx], evecs[idx] = np.linalg.eigh(cov[idx])
    ev = np.sqrt(np.maximum(evals, 0))  # ascending: thickness, width, length
    side = ev * np.sqrt(12)
    flat = (ev[:, 0] < cfg.support_flat_rms_m) & (side[:, 2] >= cfg.support_min_extent_m)
    flat &= side[:, 1] >= cfg.support_min_width_m
    # a long narrow strip: a wall's rim or a board's front edge (no object is this long and this narrow);
    # its mean width is its area (cells x cell side^2) over its length, which holds round a corner too
    if cells.fx > 0:
        area = cnt * (cells.s * np.maximum(mu[2], 0) / cells.fx) ** 2
        strip = (side[:, 2] >= cfg.support_min_extent_m) & (area < cfg.support_strip_width_m * side[:, 2])
        flat |= strip
    if planes and cfg.support_keep_layers and cfg.support_layer_m > 0 and flat.any():
        cos_par = np.cos(np.deg2rad(cfg.support_parallel_deg))
        for p in planes:  # the mean height over the plane, where the plate (or strip) is parallel to it
            par = np.abs(evecs[:, :, 0] @ p.normal) > cos_par
            height = mu[0] * p.normal[0] + mu[1] * p.normal[1] + mu[2] * p.normal[2] + p.offset
            flat &= ~(par & (height > cfg.plane_distance_m / 2) & (height < cfg.support_layer_m))
    return Kept(kept.keep & ~flat, kept.sel, ls)


def rank(cl: Clusters, keep: np.ndarray, cfg: SegmenterConfig) -> tuple[np.ndarray, int, int]:
    """(cell labels 1..K of the kept clusters, largest first, at most max_proposals; dropped; truncated)."""
    sizes, n = cl.sizes, cl.n
    cand = np.flatnonzero(keep)
    order = cand[np.argsort(-sizes[cand], kind="stable")]
    truncated = max(0, len(order) - cfg.max_proposals)
    order = order[: cfg.max_proposals]
    lut = np.zeros(n, np.uint16)
    lut[order] = np.arange(1, len(order) + 1, dtype=np.uint16)
    num_dropped = int(np.count_nonzero(sizes[1:] > 0)) - len(order) - truncated
    return lut[cl.lab], max(num_dropped, 0), truncated


def warm_up() -> None:
    """Compile (or load from numba's cache) the size and box kernels for both label types (grow's, merging's)."""
    if HAVE_NUMBA:
        w = np.ones(4, np.float32)
        lo, sel = np.zeros((2, 3), np.float32), np.ones(4, bool)
        for dt in (np.int32, np.int64):
            _sizes_kernel(np.zeros(4, dt), w, 2)
            _ranges_kernel(np.zeros(4, dt), sel, w, w, w, lo, lo.copy())
            _moments_kernel(np.arange(4), np.zeros(4, dt), w, w, w, 2)
            _heights_kernel(np.arange(4), np.zeros(4, dt), w, w, w, np.ones(3), 0.0, 2)
        _components_kernel(
            np.ones((2, 2), bool), np.ones((2, 1), bool), np.ones((1, 2), bool), np.empty((2, 2), np.int32)
        )
