"""Stage 3, planes: RANSAC removal of large planes (the table, the floor, a wall). Hypotheses come from random
triplets of nearby cells, scored on a sample in one matrix product and refitted by least squares; planes are
removed one after another while one holds `plane_min_share` of the cells.

With `support_planes` > 0 (refined) smaller planes are removed too when they bound the scene: a bin's or a
shelf's walls, a floor seen past an object. Such a plane holds at least `support_plane_min_share` of the
cells, spans at least `support_min_extent_m`, and hardly anything lies behind it (at most
`support_max_behind_share` of the other cells, removed ones included, more than 3 cm behind it): an
object's face always has its support (the floor, a wall) behind it, a wall does not. Under a dot pattern its main
piece is also at least `support_band_width_m` wide (a pipe's side is a long band) and it is no layer lying just
in front of a parallel removed plane (`support_layer_m`: a cloth on a bin's floor). A rejected plane's cells
seed no further hypotheses."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from services.segmenter.jit import HAVE_NUMBA, njit
from services.segmenter.sides import _sides
from services.segmenter.sides import warm_up as sides_warm_up

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig


_K3 = np.ones((3, 3), np.uint8)


@dataclass
class Plane:
    normal: np.ndarray  # (3,) unit, oriented towards the camera
    offset: float  # n . p + offset = 0 on the plane (offset > 0: camera on the normal's side)
    inliers: int
    under: tuple[int, ...] = ()  # the removed planes this one lies under (faces.release_over)

    def distance(self, pts: np.ndarray) -> np.ndarray:
        return np.abs(pts @ self.normal + self.offset)


def _clamp(a: np.ndarray, n: int) -> np.ndarray:
    """np.clip(a, 0, n - 1) without np.clip's per-call dtype checks (a tenth of a millisecond each)."""
    return np.minimum(np.maximum(a, 0), n - 1)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """np.cross of (N, 3) rows, the same products and differences without its axis handling (~20 us a call)."""
    u0, u1, u2 = u[:, 0], u[:, 1], u[:, 2]
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], 1)


def _hypotheses_kernel(pts, pos, flat_idx, first, off, h, w, hyp, hoff):
    """Plane hypotheses through the triplets, in float32 like the numpy code in `ransac_planes` (the same
    products, left-to-right sums and divisions: the same bits)."""
    for t in range(first.shape[0]):
        a = first[t]
        fi, fj = flat_idx[a] // w, flat_idx[a] % w
        b = pos[min(max(fi + off[0, 0, t], 0), h - 1) * w + min(max(fj + off[0, 1, t], 0), w - 1)]
        c = pos[min(max(fi + off[1, 0, t], 0), h - 1) * w + min(max(fj + off[1, 1, t], 0), w - 1)]
        good = b >= 0 and c >= 0
        b, c = max(b, 0), max(c, 0)
        u0, u1, u2 = pts[b, 0] - pts[a, 0], pts[b, 1] - pts[a, 1], pts[b, 2] - pts[a, 2]
        v0, v1, v2 = pts[c, 0] - pts[a, 0], pts[c, 1] - pts[a, 1], pts[c, 2] - pts[a, 2]
        x, y, z = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
        norm = np.sqrt(x * x + y * y + z * z)
        if norm < 1e-9 or not good:
            norm = np.float32(np.inf)
        x, y, z = x / norm, y / norm, z / norm
        hyp[t, 0], hyp[t, 1], hyp[t, 2] = x, y, z
        hoff[t] = -(x * pts[a, 0] + y * pts[a, 1] + z * pts[a, 2])


def _inliers_kernel(pts, normals, n, po, thr, cos_lim, fmask, out):
    """`fmask & (|pts . n + po| < thr) & (|normals . n| > cos_lim)` in one pass; returns the count."""
    count = 0
    for i in range(pts.shape[0]):
        ok = False
        if fmask[i] and abs(pts[i, 0] * n[0] + pts[i, 1] * n[1] + pts[i, 2] * n[2] + po) < thr:
            ok = abs(normals[i, 0] * n[0] + normals[i, 1] * n[1] + normals[i, 2] * n[2]) > cos_lim
        out[i] = ok
        count += ok
    return count


def _score_kernel(dist, cos, hoff, thr, cos_lim):
    """Per hypothesis t, the sample points with |dist[:, t] + hoff[t]| < thr and |cos[:, t]| > cos_lim."""
    counts = np.zeros(dist.shape[1], np.int64)
    for i in range(dist.shape[0]):
        for t in range(dist.shape[1]):
            if abs(dist[i, t] + hoff[t]) < thr and abs(cos[i, t]) > cos_lim:
                counts[t] += 1
    return counts


def _free_kernel(on_plane, tried):
    """np.flatnonzero(~on_plane & ~tried) in one pass."""
    n = 0
    for i in range(on_plane.shape[0]):
        n += not (on_plane[i] or tried[i])
    out = np.empty(n, np.int64)
    n = 0
    for i in range(on_plane.shape[0]):
        if not (on_plane[i] or tried[i]):
            out[n] = i
            n += 1
    return out


def _rows_kernel(a, b, rows):
    """(a[rows], b[rows]) of two (N, 3) arrays."""
    out_a, out_b = np.empty((rows.shape[0], 3), a.dtype), np.empty((rows.shape[0], 3), b.dtype)
    for r in range(rows.shape[0]):
        i = rows[r]
        for c in range(3):
            out_a[r, c] = a[i, c]
            out_b[r, c] = b[i, c]
    return out_a, out_b


def _centred_kernel(pts, rows):
    """q = pts[rows] as float64, centred on its mean: (q - mu, mu), as numpy's `q.mean(0, dtype=np.float64)`
    (the rows of a C-ordered array added one after another) and `q - mu` give them."""
    n = rows.shape[0]
    s0 = s1 = s2 = 0.0
    for r in range(n):
        i = rows[r]
        s0 += np.float64(pts[i, 0])
        s1 += np.float64(pts[i, 1])
        s2 += np.float64(pts[i, 2])
    mu = np.array([s0 / n, s1 / n, s2 / n])
    qc = np.empty((n, 3))
    for r in range(n):
        i = rows[r]
        for c in range(3):
            qc[r, c] = np.float64(pts[i, c]) - mu[c]
    return qc, mu


_hypotheses_kernel = njit(_hypotheses_kernel)
_inliers_kernel = njit(_inliers_kernel)
_score_kernel = njit(_score_kernel)
_centred_kernel = njit(_centred_kernel)
_free_kernel = njit(_free_kernel)
_rows_kernel = njit(_rows_kernel)


def warm_up() -> None:
    """Compile (or load from numba's cache) the RANSAC kernels on a tiny input."""
    if not HAVE_NUMBA:
        return
    pts = np.ones((4, 3), np.float32)
    hyp, hoff = np.empty((2, 3), np.float32), np.empty(2, np.float32)
    _hypotheses_kernel(pts, np.zeros(4, np.int64), np.arange(4), np.zeros(2, np.int64),
                       np.zeros((2, 2, 2), np.int64), 2, 2, hyp, hoff)  # fmt: skip
    sel = np.ones(4, bool)
    _inliers_kernel(pts, pts, pts[0], np.float32(0), np.float32(9), np.float32(0), sel, sel.copy())
    _centred_kernel(pts, np.flatnonzero(sel))
    _rows_kernel(pts, pts, _free_kernel(sel, ~sel))
    _score_kernel(pts @ hyp.T, pts @ hyp.T, hoff, np.float32(1), np.float32(0))
    k, f = np.zeros(1, np.int64), np.float32(0)
    _behind_kernel(pts, sel, np.zeros(4, np.int32), pts[0], f, f, f, f, k, k, np.zeros(1, np.int8), hoff)
    sides_warm_up()


def ransac_planes(
    pts: np.ndarray,
    normals: np.ndarray,
    grid_shape: tuple[int, int],
    flat_idx: np.ndarray,
    cfg: SegmenterConfig,
    rng: np.random.Generator,
    dots: bool = False,
) -> tuple[list[Plane], np.ndarray, np.ndarray]:
    """Remove large planes one after another; returns the planes, the per-point 'on a plane' flags and which
    plane removed each point (-1: none).

    `pts`/`normals` are (N, 3) for the valid cells whose flat grid indices are `flat_idx`. Triplets are
    drawn near each other on the grid (a plane is locally likely), scored on a sample in one matrix product.
    """
    total = len(pts)
    h, w = grid_shape
    on_plane = np.zeros(total, bool)
    plane_id = np.full(total, -1, np.int32)  # which removed plane a cell is on
    planes: list[Plane] = []
    cos_lim = np.float32(np.cos(np.deg2rad(cfg.plane_normal_angle_deg)))
    thr = np.float32(cfg.plane_distance_m)
    need = max(3, int(np.ceil(cfg.plane_min_share * total)))
    extra = cfg.support_planes if cfg.method == "refined" else 0  # the paper removes large planes only
    small = extra > 0
    need_small = max(3, int(np.ceil(cfg.support_plane_min_share * total))) if small else need
    tried = np.zeros(total, bool)  # cells of rejected planes: no more hypotheses from them
    support_phase = False
    pos = np.full(h * w, -1, np.int64)  # grid index -> row in pts
    pos[flat_idx] = np.arange(total)
    radius = max(3, min(h, w) // 6)
    k = cfg.ransac_iterations
    jit = cfg.compiled and HAVE_NUMBA  # (kernels with the numpy code's bits, below)
    for _ in range(cfg.max_planes + 2 * extra + 3):  # a few rejected support candidates at most
        if len(planes) >= cfg.max_planes + extra:
            break
        free = _free_kernel(on_plane, tried) if jit else np.flatnonzero(~on_plane & ~tried)
        if len(free) < need_small:
            break
        first = free[rng.integers(0, len(free), k)]
        off = rng.integers(-radius, radius + 1, (2, 2, k))
        if jit:
            hyp, hoff = np.empty((k, 3), np.float32), np.empty(k, np.float32)
            _hypotheses_kernel(pts, pos, flat_idx, first, off, h, w, hyp, hoff)
        else:
            fi, fj = np.divmod(flat_idx[first], w)
            second = pos[_clamp(fi + off[0, 0], h) * w + _clamp(fj + off[0, 1], w)]
            third = pos[_clamp(fi + off[1, 0], h) * w + _clamp(fj + off[1, 1], w)]
            good = (second >= 0) & (third >= 0)
            a, b, c = pts[first], pts[np.maximum(second, 0)], pts[np.maximum(third, 0)]
            hyp = _cross(b - a, c - a)
            norm = np.linalg.norm(hyp, axis=1, keepdims=True)
            norm[(norm[:, 0] < 1e-9) | ~good] = np.inf
            hyp = (hyp / norm).astype(np.float32)
            hoff = -(hyp * a).sum(1)
        sample = free[rng.integers(0, len(free), min(len(free), cfg.ransac_sample_points))]
        sp, sn = _rows_kernel(pts, normals, sample) if jit else (pts[sample], normals[sample])
        if jit:  # (the products stay BLAS's: the kernel only counts)
            best = int(np.argmax(_score_kernel(sp @ hyp.T, sn @ hyp.T, hoff, thr, cos_lim)))
        else:
            inl = np.abs(sp @ hyp.T + hoff) < thr
            with np.errstate(invalid="ignore"):
                inl &= np.abs(sn @ hyp.T) > cos_lim
            best = int(np.argmax(np.count_nonzero(inl, axis=0)))
        pn, po = hyp[best].astype(np.float64), float(hoff[best])
        if not np.isfinite(pn).all() or pn @ pn < 0.5:
            break
        fmask = ~on_plane

        def inliers(pn: np.ndarray, po: float, fmask: np.ndarray = fmask) -> tuple[np.ndarray, int]:
            n32 = pn.astype(np.float32)
            if jit:
                sel = np.empty(total, bool)
                return sel, int(_inliers_kernel(pts, normals, n32, np.float32(po), thr, cos_lim, fmask, sel))
            with np.errstate(invalid="ignore"):
                sel = fmask & (np.abs(pts @ n32 + np.float32(po)) < thr) & (np.abs(normals @ n32) > cos_lim)
            return sel, int(np.count_nonzero(sel))

        for _refit in range(cfg.ransac_refits):  # least squares on the inliers (smallest scatter axis)
            sel, count = inliers(pn, po)
            if count < 3:
                break
            if jit:  # (the rows only, not a copy of the inliers and then of their sample)
                rows = np.flatnonzero(sel)
                if count > 5000:
                    rows = rows[rng.integers(0, count, 5000)]
                qc, mu = _centred_kernel(pts, rows)
            else:
                q = pts[sel]
                if len(q) > 5000:
                    q = q[rng.integers(0, len(q), 5000)]
                mu = q.mean(0, dtype=np.float64)
                qc = q - mu
            _, vecs = np.linalg.eigh(qc.T @ qc)
            pn = vecs[:, 0]
            po = float(-pn @ mu)
        if po < 0:
            pn, po = -pn, -po
        sel, count = inliers(pn, po)
        large = count >= need and len(planes) < cfg.max_planes and not support_phase
        if not large:
            if not small or count < need_small:
                break
            if not support_phase:  # the large planes first (a floor seen past a wall is behind the wall)
                support_phase = True
                continue
            if not _bounding(pts, sel, plane_id, planes, pn, po, cfg, flat_idx, grid_shape, dots):
                tried |= sel
                continue
        if support_phase:  # a rejected candidate may bound the scene once what lay behind it is gone
            tried[:] = False
        plane_id[sel] = len(planes)
        planes.append(Plane(pn.astype(np.float64), po, count))
        on_plane |= sel
    return planes, on_plane, plane_id


def _main_piece(sel: np.ndarray, flat_idx: np.ndarray, grid_shape: tuple[int, int]) -> np.ndarray:
    """The inliers in the largest 8-connected piece of the grid: a wall is one
    piece, where the coplanar faces of two objects apart are two."""
    img = np.zeros(grid_shape[0] * grid_shape[1], np.uint8)
    img[flat_idx[sel]] = 1
    img = img.reshape(grid_shape)
    n, lab = cv2.connectedComponents(img, connectivity=8)
    lab = lab.ravel()[flat_idx]
    if n <= 2:
        return sel
    main = np.argmax(np.bincount(lab[sel], minlength=n)[1:]) + 1
    return sel & (lab == main)


def _bounding(
    pts: np.ndarray,
    sel: np.ndarray,
    plane_id: np.ndarray,
    planes: list[Plane],
    pn: np.ndarray,
    po: float,
    cfg: SegmenterConfig,
    flat_idx: np.ndarray,
    grid_shape: tuple[int, int],
    dots: bool = False,
) -> bool:
    """A support plane: one piece wide enough (`_main_piece`: a box's face and a can's front side by side are
    not), and (almost) nothing behind it. Cells of a removed plane that crosses the candidate (a shelf's front
    face under its board, the room's floor outside a bin's wall) are not behind it in that sense: an
    object's face has its support behind it, parallel to it. Nor is what lies more than `support_behind_max_m` behind and on no removed plane:
    the room seen past a shelf's board, noisy and far (a removed parallel plane counts at any depth: the
    floor under a table behind a layer of flat objects on it)."""
    jit = cfg.compiled and HAVE_NUMBA
    sides = _sides(pts, sel, jit)
    if sides[0] < cfg.support_min_extent_m:
        return False
    main = _main_piece(sel, flat_idx, grid_shape)
    main_len, main_width = sides if main is sel else _sides(pts, main, jit)
    # under a dot pattern (only there: on a D435's dense frames they cost 8 points of overlap F): the side
    # of a pipe or a stick is long but a band, and a cloth lying on the floor is a layer on it
    if dots and main_width < cfg.support_band_width_m:
        return False
    if dots and _layer_on(pts, main, pn, planes, plane_id, cfg, flat_idx, grid_shape):
        return False
    if cfg.compiled and HAVE_NUMBA:
        return _behind_compiled(pts, sel, plane_id, planes, pn, po, main_len, cfg)
    rest = ~sel  # removed planes count: an object's face has its (removed) floor behind it
    n_rest = int(rest.sum())
    if n_rest == 0:
        return True
    d = pts[rest] @ pn.astype(np.float32) + np.float32(po)
    pid = plane_id[rest]
    # a removed plane far behind counts (the floor under a table, seen past a layer of flat objects on it),
    # unless the candidate is longer than any object: a shelf's board with the room's floor far below it
    far_counts = main_len < cfg.support_wall_extent_m
    behind = (d < -0.03) & ((d > -cfg.support_behind_max_m) | ((pid >= 0) & far_counts))
    if planes:
        cos = np.abs(np.array([p.normal for p in planes]) @ pn)
        n_back = np.bincount(pid[(d < -0.03) & (pid >= 0)], minlength=len(planes))
        n_front = np.bincount(pid[(d > 0.03) & (pid >= 0)], minlength=len(planes))
        one_side = n_front <= cfg.support_front_share * (n_back + n_front)
        if not one_side.all():  # a wall larger than any object may cross a floor on both sides
            one_side |= main_len >= cfg.support_wall_extent_m
        crossing = cos < np.cos(np.deg2rad(cfg.support_parallel_deg))
        behind &= ~np.r_[crossing & one_side, False][pid]  # (index -1: no plane)
    return int(behind.sum()) <= cfg.support_max_behind_share * n_rest


def _behind_kernel(pts, sel, plane_id, n32, po, lo, hi, far, n_back, n_front, excl, d):
    """The rest of `_bounding` in two passes over the cells off the candidate: with `excl` None-like (-1) the
    first pass fills d (pts . n + po, float32 as numpy's), n_back / n_front per removed plane and returns the
    cell count; the second counts the cells behind it (`lo` > d > `far`, or on a removed plane not in excl:
    excl 1 never counts, excl 2 not past `far`)."""
    n_rest = 0
    behind = 0
    first = excl[0] < 0
    for i in range(pts.shape[0]):
        if sel[i]:
            continue
        n_rest += 1
        if first:
            v = pts[i, 0] * n32[0] + pts[i, 1] * n32[1] + pts[i, 2] * n32[2] + po
            d[i] = v
            p = plane_id[i]
            if p >= 0:
                if v < lo:
                    n_back[p] += 1
                if v > hi:
                    n_front[p] += 1
        else:
            v, p = d[i], plane_id[i]
            if v < lo and (v > far or (p >= 0 and excl[p] != 2)) and not (p >= 0 and excl[p] == 1):
                behind += 1
    return n_rest if first else behind


_behind_kernel = njit(_behind_kernel)


def _behind_compiled(
    pts: np.ndarray, sel: np.ndarray, plane_id: np.ndarray, planes: list[Plane], pn: np.ndarray, po: float,
    main_len: float, cfg: SegmenterConfig,
) -> bool:  # fmt: skip
    """`_bounding`'s test of what lies behind the candidate, compiled (the numpy code's float32 values and
    comparisons: numpy compares float32 with a Python float in float32)."""
    f32 = np.float32
    k = max(len(planes), 1)
    n_back, n_front, d = np.zeros(k, np.int64), np.zeros(k, np.int64), np.empty(len(pts), np.float32)
    lo, hi, far = f32(-0.03), f32(0.03), f32(-cfg.support_behind_max_m)
    args = (pts, sel, plane_id, pn.astype(f32), f32(po), lo, hi, far, n_back, n_front)
    n_rest = _behind_kernel(*args, np.full(k, -1, np.int8), d)
    if n_rest == 0:
        return True
    excl = np.zeros(k, np.int8)
    if planes:
        cos = np.abs(np.array([p.normal for p in planes]) @ pn)
        one_side = n_front <= cfg.support_front_share * (n_back + n_front)
        if not one_side.all():  # a wall larger than any object may cross a floor on both sides
            one_side |= main_len >= cfg.support_wall_extent_m
        excl[:] = (cos < np.cos(np.deg2rad(cfg.support_parallel_deg))) & one_side
        if main_len >= cfg.support_wall_extent_m:  # (as the numpy code's far_counts)
            excl[excl == 0] = 2
    return int(_behind_kernel(*args, excl, d)) <= cfg.support_max_behind_share * n_rest


def _layer_on(
    pts: np.ndarray, main: np.ndarray, pn: np.ndarray, planes: list[Plane], plane_id: np.ndarray,
    cfg: SegmenterConfig, flat_idx: np.ndarray, grid_shape: tuple[int, int],
) -> bool:  # fmt: skip
    """A candidate parallel to a removed plane, lying just in front of it (within `support_layer_m`) and
    bordered by it in the image (a share `support_layer_ring` of the removed cells around its main piece) is a
    layer on that support: a cloth, a plate or a book lying flat on a bin's floor or a shelf's board. A bin's
    floor just above the room's floor is no layer: its walls and objects, not the room's floor, border it."""
    if cfg.support_layer_m <= 0 or not planes:
        return False
    h, w = grid_shape
    img = np.zeros(h * w, np.uint8)
    img[flat_idx[main]] = 1
    img = img.reshape(h, w)
    ring = (cv2.dilate(img, _K3, iterations=2) > 0) & (img == 0)
    pid = np.full(h * w, -1, np.int32)
    pid[flat_idx] = plane_id
    around = pid.reshape(h, w)[ring]
    around = around[around >= 0]
    if len(around) == 0:
        return False
    share = np.bincount(around, minlength=len(planes)) / max(int(ring.sum()), 1)  # of all cells around
    q = pts[main]
    q = q[:: max(1, len(q) // 500)]
    cos_par = np.cos(np.deg2rad(cfg.support_parallel_deg))
    for k, p in enumerate(planes):
        if abs(float(p.normal @ pn)) < cos_par or share[k] < cfg.support_layer_ring:
            continue
        d = float(np.median(q @ p.normal.astype(np.float32) + np.float32(p.offset)))
        if cfg.plane_distance_m / 2 < d < cfg.support_layer_m:
            return True
    return False
