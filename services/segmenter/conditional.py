"""The paper's conditional clustering on an organised image grid (numpy + OpenCV + numba; no KD-tree, no Zenoh).

Cells are s x s pixel blocks whose side is about `cell_size_m` at the frame's median depth (the "voxels"): a
cell holds the mean 3D point, intensity and normal of its pixels, and its four grid neighbours are the voxel
neighbours of the paper. Stages:

1. cell statistics by area resizing (means of z, z^2, colour over valid pixels; cells that straddle a
   depth edge are marked mixed and left to the pixel stage);
2. normals from neighbouring-cell differences (one-sided across depth jumps), smoothed in "refined" mode;
3. RANSAC plane removal: hypotheses from nearby random triplets scored in one matrix product on a sample,
   refitted by least squares, repeated while a plane holds `plane_min_share` of the cells;
4. the connectability test on every horizontal and vertical cell pair, and connected components with
   OpenCV on a (2h-1, 2w-1) node/edge image (exactly the components of the cell graph). "refined" adds:
   normals recomputed without the planes, cues also tested across the pair (k-1 to k+2), shape links only
   between cells off a crease, convex creases (LCCP-style, with a sanity test) and colour links up to an
   angle, fragment merging and a support-plane filter;
5. size limits, then pixel masks: each valid pixel takes the label of the cell (its own or one of the 8
   around it) whose depth it matches, so masks follow depth edges to the pixel.

The cell loops (normals, edge tests, pixel stage) have numba kernels (`cache=True`) with the same results as
the numpy code beside them (checked by the tests); without numba the numpy code runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy import ndimage

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig


try:  # compiled kernels for the cell-level loops (same results as the numpy code beside them); numpy if absent
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False


@dataclass
class Plane:
    normal: np.ndarray  # (3,) unit, oriented towards the camera
    offset: float  # n . p + offset = 0 on the plane (offset > 0: camera on the normal's side)
    inliers: int

    def distance(self, pts: np.ndarray) -> np.ndarray:
        return np.abs(pts @ self.normal + self.offset)


@dataclass
class BlockResult:
    labels: np.ndarray  # (H, W) uint16 pixel labels 1..K (0 = none), sorted by size
    block: int  # block side in pixels
    planes: list[Plane]
    num_clusters_raw: int
    num_dropped: int
    num_truncated: int
    timings_ms: dict[str, float]
    cells: dict[str, np.ndarray] | None = (
        None  # per-cell arrays for inspection (labels before filtering, ...)
    )
    slices: list | None = None  # per label: pixel window (slice, slice) that holds its mask


def choose_block_px(z: np.ndarray, fx: float, cfg: SegmenterConfig) -> int:
    if cfg.block_px > 0:
        return int(cfg.block_px)
    sub = z[::8, ::8]
    sub = sub[sub > 0]
    if sub.size == 0:
        return int(cfg.min_block_px)
    s = cfg.cell_size_m * fx / float(np.median(sub))
    return int(np.clip(round(s), cfg.min_block_px, cfg.max_block_px))


def _area_mean(img: np.ndarray, s: int, h: int, w: int) -> np.ndarray:
    return cv2.resize(img[: h * s, : w * s], (w, h), interpolation=cv2.INTER_AREA)


def _cross(a: tuple, b: tuple) -> tuple:
    ax, ay, az = a
    bx, by, bz = b
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


def _normals_kernel(px, py, pz, ok, lim, step, nx, ny, nz):
    """`block_normals` in one compiled pass (same arithmetic order)."""
    h, w = px.shape
    t = np.zeros((2, 3), np.float32)
    for i in range(h):
        for j in range(w):
            t[:] = 0
            for axis in range(2):
                for side in range(2):  # forward (k -> k+step), then backward (k-step -> k)
                    if axis == 1:
                        i0, j0, i1, j1 = (i, j, i, j + step) if side == 0 else (i, j - step, i, j)
                    else:
                        i0, j0, i1, j1 = (i, j, i + step, j) if side == 0 else (i - step, j, i, j)
                    if i0 < 0 or j0 < 0 or i1 >= h or j1 >= w:
                        continue
                    dz = pz[i1, j1] - pz[i0, j0]
                    if ok[i0, j0] and ok[i1, j1] and abs(dz) < lim:
                        t[axis, 0] += px[i1, j1] - px[i0, j0]
                        t[axis, 1] += py[i1, j1] - py[i0, j0]
                        t[axis, 2] += dz
            ax, ay, az = t[0, 0], t[0, 1], t[0, 2]  # ty (axis 0) x tx (axis 1)
            bx, by, bz = t[1, 0], t[1, 1], t[1, 2]
            cx_ = ay * bz - az * by
            cy_ = az * bx - ax * bz
            cz_ = ax * by - ay * bx
            norm = np.sqrt(cx_ * cx_ + cy_ * cy_ + cz_ * cz_)
            if not ok[i, j] or norm < 1e-12:
                nx[i, j] = np.nan
                ny[i, j] = np.nan
                nz[i, j] = np.nan
                continue
            sign = (
                np.float32(-1.0) if cx_ * px[i, j] + cy_ * py[i, j] + cz_ * pz[i, j] > 0 else np.float32(1.0)
            )
            inv = sign / norm
            nx[i, j] = cx_ * inv
            ny[i, j] = cy_ * inv
            nz[i, j] = cz_ * inv


if HAVE_NUMBA:
    _normals_kernel = numba.njit(cache=True, nogil=True)(_normals_kernel)


def block_normals(pts: tuple, ok: np.ndarray, jump_m: float, step: int = 1, compiled: bool = True) -> tuple:
    """Normals (nx, ny, nz) from differences to neighbouring blocks `step` away.

    Each tangent is the sum of the forward and backward differences that are available; a difference
    across a depth jump (> jump_m per step) or to an invalid block is left out (one-sided at edges).
    """
    px, py, pz = pts
    lim = jump_m * step
    if compiled and HAVE_NUMBA:
        out = tuple(np.empty_like(px, dtype=np.float32) for _ in range(3))
        _normals_kernel(px, py, pz, ok, np.float32(lim), int(step), *out)
        return out

    def tangent(axis: int) -> tuple:
        if axis == 1:
            a, b = (slice(None), slice(None, -step)), (slice(None), slice(step, None))
        else:
            a, b = (slice(None, -step), slice(None)), (slice(step, None), slice(None))
        dz = pz[b] - pz[a]
        good = (ok[a] & ok[b] & (np.abs(dz) < lim)).astype(np.float32)
        out = []
        for ch, d in ((px, None), (py, None), (pz, dz)):
            diff = (ch[b] - ch[a] if d is None else d) * good
            t = np.zeros_like(ch)
            t[a] += diff
            t[b] += diff
            out.append(t)
        return tuple(out)

    tx, ty = tangent(1), tangent(0)
    nx, ny, nz = _cross(ty, tx)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    bad = ~ok | (norm < 1e-12)
    # orient towards the camera at the origin: n . p < 0
    sign = np.where(nx * px + ny * py + nz * pz > 0, -1.0, 1.0).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(bad, np.nan, sign / norm).astype(np.float32)
    return nx * inv, ny * inv, nz * inv


def smooth_normals(n: tuple, radius: int) -> tuple:
    if radius <= 0:
        return n
    good = np.isfinite(n[0])
    k = 2 * radius + 1
    acc = [
        cv2.boxFilter(
            np.where(good, c, 0).astype(np.float32),
            -1,
            (k, k),
            normalize=False,
            borderType=cv2.BORDER_CONSTANT,
        )
        for c in n
    ]
    norm = np.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(good & (norm > 1e-12), 1.0 / norm, np.nan).astype(np.float32)
    return acc[0] * inv, acc[1] * inv, acc[2] * inv


def ransac_planes(
    pts: np.ndarray,
    normals: np.ndarray,
    grid_shape: tuple[int, int],
    flat_idx: np.ndarray,
    cfg: SegmenterConfig,
    rng: np.random.Generator,
) -> tuple[list[Plane], np.ndarray]:
    """Remove large planes one after another; returns the planes and the per-point 'on a plane' flags.

    `pts`/`normals` are (N, 3) for the valid cells whose flat grid indices are `flat_idx`. Triplets are
    drawn near each other on the grid (a plane is locally likely), scored on a sample in one matrix product.
    """
    total = len(pts)
    h, w = grid_shape
    on_plane = np.zeros(total, bool)
    planes: list[Plane] = []
    cos_lim = np.float32(np.cos(np.deg2rad(cfg.plane_normal_angle_deg)))
    thr = np.float32(cfg.plane_distance_m)
    need = max(3, int(np.ceil(cfg.plane_min_share * total)))
    pos = np.full(h * w, -1, np.int64)  # grid index -> row in pts
    pos[flat_idx] = np.arange(total)
    radius = max(3, min(h, w) // 6)
    k = cfg.ransac_iterations
    for _ in range(cfg.max_planes):
        free = np.flatnonzero(~on_plane)
        if len(free) < need:
            break
        first = free[rng.integers(0, len(free), k)]
        fi, fj = np.divmod(flat_idx[first], w)
        off = rng.integers(-radius, radius + 1, (2, 2, k))
        second = pos[np.clip(fi + off[0, 0], 0, h - 1) * w + np.clip(fj + off[0, 1], 0, w - 1)]
        third = pos[np.clip(fi + off[1, 0], 0, h - 1) * w + np.clip(fj + off[1, 1], 0, w - 1)]
        good = (second >= 0) & (third >= 0)
        a, b, c = pts[first], pts[np.maximum(second, 0)], pts[np.maximum(third, 0)]
        hyp = np.cross(b - a, c - a)
        norm = np.linalg.norm(hyp, axis=1, keepdims=True)
        norm[(norm[:, 0] < 1e-9) | ~good] = np.inf
        hyp = (hyp / norm).astype(np.float32)
        hoff = -(hyp * a).sum(1)
        sample = free[rng.integers(0, len(free), min(len(free), cfg.ransac_sample_points))]
        sp, sn = pts[sample], normals[sample]
        inl = np.abs(sp @ hyp.T + hoff) < thr
        with np.errstate(invalid="ignore"):
            inl &= np.abs(sn @ hyp.T) > cos_lim
        best = int(np.argmax(np.count_nonzero(inl, axis=0)))
        pn, po = hyp[best].astype(np.float64), float(hoff[best])
        if not np.isfinite(pn).all() or pn @ pn < 0.5:
            break
        fmask = ~on_plane

        def inliers(pn: np.ndarray, po: float, fmask: np.ndarray = fmask) -> np.ndarray:
            n32 = pn.astype(np.float32)
            with np.errstate(invalid="ignore"):
                return fmask & (np.abs(pts @ n32 + np.float32(po)) < thr) & (np.abs(normals @ n32) > cos_lim)

        for _refit in range(cfg.ransac_refits):  # least squares on the inliers (smallest scatter axis)
            sel = inliers(pn, po)
            if sel.sum() < 3:
                break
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
        sel = inliers(pn, po)
        count = int(sel.sum())
        if count < need:
            break
        planes.append(Plane(pn.astype(np.float64), po, count))
        on_plane |= sel
    return planes, on_plane


def _components(active: np.ndarray, eh: np.ndarray, ev: np.ndarray) -> tuple[np.ndarray, int]:
    """Connected components of the block graph, via a node/edge image and OpenCV's 4-connected labelling."""
    h, w = active.shape
    grid = np.zeros((2 * h - 1, 2 * w - 1), np.uint8)
    grid[::2, ::2] = active
    grid[::2, 1::2] = eh
    grid[1::2, ::2] = ev
    n, lab = cv2.connectedComponents(grid, connectivity=4, ltype=cv2.CV_32S)
    return lab[::2, ::2].copy(), int(n)


def _shifted(arr: np.ndarray, axis: int, offset: int, n: int) -> np.ndarray:
    """arr[k + offset] for the n edges k along `axis`, NaN where k + offset leaves the grid."""
    pad = [(0, 0), (0, 0)]
    pad[axis] = (2, 2)
    padded = np.pad(arr, pad, constant_values=np.nan)
    sl = [slice(None), slice(None)]
    sl[axis] = slice(offset + 2, offset + 2 + n)
    return padded[tuple(sl)]


def flat_cells(pts: tuple, nrm: tuple, cfg: SegmenterConfig) -> np.ndarray:
    """Cells whose normal agrees (within sigma_s) with all of their distance-connected 4-neighbours.

    A cell on a crease or a tight curve gets a blend of two directions that may happen to match a touching
    object's face; such cells must not link by the shape cue alone.
    """
    cos_s = np.float32(np.cos(np.deg2rad(cfg.normal_angle_deg)))
    lim2 = np.float32(cfg.distance_threshold_m**2)
    flat = np.isfinite(nrm[0])
    with np.errstate(invalid="ignore"):
        for axis in (0, 1):
            a = (slice(None), slice(None, -1)) if axis == 1 else (slice(None, -1), slice(None))
            b = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
            near = sum((c[b] - c[a]) ** 2 for c in pts) < lim2
            bent = near & ~(sum(c[a] * c[b] for c in nrm) > cos_s)
            flat[a] &= ~bent
            flat[b] &= ~bent
    return flat


def _edge_tests(
    pts: tuple, nrm: tuple, inten: np.ndarray, axis: int, cfg: SegmenterConfig, flat: np.ndarray | None = None
) -> tuple:
    """Connectability of every pair of neighbouring cells along `axis`; returns (connected, distance-ok)."""
    n = pts[0].shape[axis] - 1
    a = (slice(None), slice(None, -1)) if axis == 1 else (slice(None, -1), slice(None))
    b = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
    dx, dy, dz = (c[b] - c[a] for c in pts)
    dist2 = dx * dx + dy * dy + dz * dz
    c_d = dist2 < np.float32(cfg.distance_threshold_m**2)
    cos_s = np.float32(np.cos(np.deg2rad(cfg.normal_angle_deg)))
    with np.errstate(invalid="ignore"):
        cos = sum(c[a] * c[b] for c in nrm)
        c_s = cos > cos_s
        di = np.abs(inten[b] - inten[a])
        c_c = di < cfg.intensity_threshold
        if cfg.method == "paper":
            return c_d & (c_s | c_c), c_d
        # refined. Normals blur a crease over a cell or two, so that a chain of small steps can bridge two
        # touching objects; every cue is also tested between the cells one further out on either side
        # (k-1 and k+2), where the crease is seen whole, and must hold on both spans.
        fa = [_shifted(c, axis, -1, n) for c in nrm]
        fb = [_shifted(c, axis, 2, n) for c in nrm]
        pa = [_shifted(c, axis, -1, n) for c in pts]
        pb = [_shifted(c, axis, 2, n) for c in pts]
        far_ok = np.isfinite(fa[0]) & np.isfinite(fb[0])
        far_ok &= (pb[2] - pa[2]) ** 2 < np.float32((3 * cfg.distance_threshold_m) ** 2)
        cos_f = sum(x * y for x, y in zip(fa, fb, strict=False))
        cos_f = np.where(far_ok, cos_f, cos)
        c_s &= cos_f > cos_s
        if flat is not None:
            c_s &= flat[a] & flat[b]
        ia, ib_ = _shifted(inten, axis, -1, n), _shifted(inten, axis, 2, n)
        di_f = np.where(far_ok, np.abs(ib_ - ia), di)
        c_c &= di_f < cfg.intensity_threshold
        # convex when (p_b - p_a) . (n_b - n_a) > 0, and clearly so: the step must cross the crease, not run
        # along it (a "twist" between two touching objects gives ~0), as in LCCP's sanity criterion
        ddx, ddy, ddz = (np.where(far_ok, y - x, d) for x, y, d in zip(pa, pb, (dx, dy, dz), strict=False))
        nax, nay, naz = (np.where(far_ok, x, c[a]) for x, c in zip(fa, nrm, strict=False))
        nbx, nby, nbz = (np.where(far_ok, y, c[b]) for y, c in zip(fb, nrm, strict=False))
        conv = ddx * (nbx - nax) + ddy * (nby - nay) + ddz * (nbz - naz)
        dn = np.sqrt(np.maximum(2 - 2 * np.minimum(cos, cos_f), 0))
        step = np.sqrt(ddx * ddx + ddy * ddy + ddz * ddz)
        convex = conv > np.float32(cfg.convexity_sanity) * step * dn
        cos_min = np.minimum(cos, cos_f)
        c_convex = convex & (cos_min > np.float32(np.cos(np.deg2rad(cfg.convex_max_angle_deg))))
        c_colour = c_c & (cos_min > np.float32(np.cos(np.deg2rad(cfg.colour_max_angle_deg))))
        conn = c_d & (c_s | c_convex | c_colour)
        if cfg.colour_cut_threshold > 0:
            conn &= np.maximum(di, di_f) < cfg.colour_cut_threshold
        return conn, c_d


def _edges_kernel(px, py, pz, nx, ny, nz, inten, paper, flat_only, sd2, cos_s, sig_c, cos_convex, cos_colour,
                  sanity, colour_cut, far_lim2, eh, dh, ev, dv):  # fmt: skip
    """Every cue of `_edge_tests` for both axes in one pass (see there for the meaning)."""
    h, w = px.shape
    flat = np.ones((h, w), np.bool_)
    if not paper and flat_only:
        for i in range(h):
            for j in range(w):
                if not np.isfinite(nx[i, j]):
                    flat[i, j] = False
        for i in range(h):
            for j in range(w):
                for axis in range(2):
                    i2, j2 = (i, j + 1) if axis == 1 else (i + 1, j)
                    if i2 >= h or j2 >= w:
                        continue
                    d2 = (
                        (px[i2, j2] - px[i, j]) ** 2
                        + (py[i2, j2] - py[i, j]) ** 2
                        + (pz[i2, j2] - pz[i, j]) ** 2
                    )
                    if d2 < sd2:
                        c = nx[i, j] * nx[i2, j2] + ny[i, j] * ny[i2, j2] + nz[i, j] * nz[i2, j2]
                        if not (c > cos_s):
                            flat[i, j] = False
                            flat[i2, j2] = False
    for i in range(h):
        for j in range(w):
            for axis in range(2):
                if axis == 1:
                    if j + 1 >= w:
                        continue
                    i2, j2, ia, ja, ib, jb = i, j + 1, i, j - 1, i, j + 2
                else:
                    if i + 1 >= h:
                        continue
                    i2, j2, ia, ja, ib, jb = i + 1, j, i - 1, j, i + 2, j
                dx = px[i2, j2] - px[i, j]
                dy = py[i2, j2] - py[i, j]
                dz = pz[i2, j2] - pz[i, j]
                d2 = dx * dx + dy * dy + dz * dz
                c_d = d2 < sd2
                cos = nx[i, j] * nx[i2, j2] + ny[i, j] * ny[i2, j2] + nz[i, j] * nz[i2, j2]
                c_s = cos > cos_s
                di = abs(inten[i2, j2] - inten[i, j])
                c_c = di < sig_c
                if paper:
                    conn = c_d and (c_s or c_c)
                else:
                    far = 0 <= ia < h and 0 <= ja < w and 0 <= ib < h and 0 <= jb < w
                    if far:
                        far = np.isfinite(nx[ia, ja]) and np.isfinite(nx[ib, jb])
                        far = far and (pz[ib, jb] - pz[ia, ja]) ** 2 < far_lim2
                    if far:
                        cos_f = nx[ia, ja] * nx[ib, jb] + ny[ia, ja] * ny[ib, jb] + nz[ia, ja] * nz[ib, jb]
                        di_f = abs(inten[ib, jb] - inten[ia, ja])
                        ex, ey, ez = px[ib, jb] - px[ia, ja], py[ib, jb] - py[ia, ja], pz[ib, jb] - pz[ia, ja]
                        conv = (ex * (nx[ib, jb] - nx[ia, ja]) + ey * (ny[ib, jb] - ny[ia, ja])
                                + ez * (nz[ib, jb] - nz[ia, ja]))  # fmt: skip
                    else:
                        cos_f, di_f, ex, ey, ez = cos, di, dx, dy, dz
                        conv = (
                            dx * (nx[i2, j2] - nx[i, j])
                            + dy * (ny[i2, j2] - ny[i, j])
                            + dz * (nz[i2, j2] - nz[i, j])
                        )
                    c_s = c_s and cos_f > cos_s and flat[i, j] and flat[i2, j2]
                    c_c = c_c and di_f < sig_c
                    if cos != cos:
                        cos_min = cos
                    else:
                        cos_min = min(cos, cos_f)
                    dn = np.sqrt(max(2 - 2 * cos_min, 0.0)) if cos_min == cos_min else np.nan
                    step = np.sqrt(ex * ex + ey * ey + ez * ez)
                    convex = conv > sanity * step * dn
                    c_convex = convex and cos_min > cos_convex
                    c_colour = c_c and cos_min > cos_colour
                    conn = c_d and (c_s or c_convex or c_colour)
                    if colour_cut > 0:
                        conn = conn and max(di, di_f) < colour_cut
                if axis == 1:
                    eh[i, j] = conn
                    dh[i, j] = c_d
                else:
                    ev[i, j] = conn
                    dv[i, j] = c_d


if HAVE_NUMBA:
    _edges_kernel = numba.njit(cache=True, nogil=True)(_edges_kernel)


def warm_up_kernels() -> None:
    if HAVE_NUMBA:
        from services.segmenter.core import SegmenterConfig

        z = np.ones((4, 4), np.float32)
        for method in ("paper", "refined"):
            edge_tests_all((z, z, z), (z, z, z), z, SegmenterConfig(method=method))
        block_normals((z, z, z), np.ones((4, 4), bool), 0.02)
        lb = np.ones((2, 2), np.uint16)
        b = np.ones((2, 2), bool)
        pl = np.zeros((1, 4))
        _pixels_kernel(z, lb, np.ones((2, 2), np.float32), b, b, b, 2, np.float32(0.02), np.float32(0.005), pl, 0.01, 1.0, 1.0, 0.0,
                       0.0, np.zeros((4, 4), np.uint16))  # fmt: skip


def edge_tests_all(
    pts: tuple, nrm: tuple, inten: np.ndarray, cfg: SegmenterConfig, compiled: bool = True
) -> tuple:
    """(eh, dh, ev, dv): connectability and distance-ok of every horizontal and vertical cell pair."""
    if not (compiled and HAVE_NUMBA):
        flat = flat_cells(pts, nrm, cfg) if cfg.method != "paper" and cfg.flat_links_only else None
        eh, dh = _edge_tests(pts, nrm, inten, 1, cfg, flat)
        ev, dv = _edge_tests(pts, nrm, inten, 0, cfg, flat)
        return eh, dh, ev, dv
    h, w = inten.shape
    eh, dh = np.zeros((h, w - 1), np.bool_), np.zeros((h, w - 1), np.bool_)
    ev, dv = np.zeros((h - 1, w), np.bool_), np.zeros((h - 1, w), np.bool_)
    f32 = np.float32
    _edges_kernel(
        *(np.ascontiguousarray(c, np.float32) for c in (*pts, *nrm, inten)),
        cfg.method == "paper",
        cfg.flat_links_only,
        f32(cfg.distance_threshold_m**2),
        f32(np.cos(np.deg2rad(cfg.normal_angle_deg))),
        f32(cfg.intensity_threshold),
        f32(np.cos(np.deg2rad(cfg.convex_max_angle_deg))),
        f32(np.cos(np.deg2rad(cfg.colour_max_angle_deg))),
        f32(cfg.convexity_sanity),
        f32(cfg.colour_cut_threshold),
        f32((3 * cfg.distance_threshold_m) ** 2),
        eh,
        dh,
        ev,
        dv,
    )
    return eh, dh, ev, dv


def _merge_fragments(
    lab: np.ndarray,
    sizes: np.ndarray,
    pairs: np.ndarray,
    min_size: float,
    tiny: np.ndarray | None = None,
    passes: int = 3,
) -> np.ndarray:
    """Merge fragments (below `min_size` pixels, or flagged `tiny` by physical size) into their largest
    distance-connected neighbour; returns the cluster -> cluster map."""
    n = len(sizes)
    mapping = np.arange(n)
    if len(pairs) == 0:
        return mapping
    for _ in range(passes):
        la, lb = mapping[pairs[:, 0]], mapping[pairs[:, 1]]
        diff = (la != lb) & (la > 0) & (lb > 0)
        la, lb = la[diff], lb[diff]
        if len(la) == 0:
            break
        cur = np.bincount(mapping, weights=sizes, minlength=n)
        src = np.concatenate([la, lb])
        dst = np.concatenate([lb, la])
        small = cur[src] < min_size
        if tiny is not None:
            small |= tiny[src]
        src, dst = src[small], dst[small]
        if len(src) == 0:
            break
        # for every small cluster pick its largest neighbour (bigger than itself, so merging never cycles)
        keep = cur[dst] > cur[src]
        src, dst = src[keep], dst[keep]
        if len(src) == 0:
            break
        order = np.lexsort((-cur[dst], src))
        src, dst = src[order], dst[order]
        first = np.r_[True, src[1:] != src[:-1]]
        target = np.arange(n)
        target[src[first]] = dst[first]
        for _ in range(8):  # resolve chains a -> b -> c
            target = target[target]
        mapping = target[mapping]
    return mapping


def _extent(lab: np.ndarray, pts: tuple, n: int, sel: np.ndarray) -> np.ndarray:
    """Largest side of every cluster's axis-aligned box over its cell centres."""
    ls = lab.ravel()[sel]
    ext = np.zeros(n, np.float32)
    for c in pts:
        v = c.ravel()[sel]
        lo = np.full(n, np.inf, np.float32)
        hi = np.full(n, -np.inf, np.float32)
        np.minimum.at(lo, ls, v)
        np.maximum.at(hi, ls, v)
        ext = np.maximum(ext, np.where(np.isfinite(hi - lo), hi - lo, 0))
    return ext


def segment_blocks(
    z: np.ndarray,
    valid: np.ndarray,
    color: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    cfg: SegmenterConfig,
    rng: np.random.Generator,
    clock,
) -> BlockResult:
    """Cluster one frame; `z` in metres (0 = invalid), `color` (H, W, 3) uint8 RGB."""
    timings: dict[str, float] = {}
    H, W = z.shape
    s = choose_block_px(z, fx, cfg)
    h, w = H // s, W // s
    if h < 3 or w < 3:
        raise ValueError(f"image: {W}x{H} is too small for {s}-pixel cells (need at least 3x3 cells)")
    vf = valid.astype(np.float32)
    share = _area_mean(vf, s, h, w)
    rgb = _area_mean(color, s, h, w).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        zb = _area_mean(z, s, h, w) / share
        z2 = _area_mean(z * z, s, h, w) / share
    # intensity per cell (ITU-R 601 luma of the cell's mean colour)
    ib = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    std = np.sqrt(np.maximum(z2 - zb * zb, 0))
    ok = (share >= cfg.min_block_valid_share) & (std <= cfg.block_depth_std())
    ok &= (zb >= cfg.min_depth_m) & (zb <= cfg.max_depth_m)
    zb = np.where(ok, zb, 0).astype(np.float32)
    uc = ((np.arange(w, dtype=np.float32) * s + (s - 1) / 2 - cx) / fx).astype(np.float32)
    vc = ((np.arange(h, dtype=np.float32) * s + (s - 1) / 2 - cy) / fy).astype(np.float32)
    pts = (uc[None, :] * zb, vc[:, None] * zb, zb)
    timings["cells"] = clock.lap()

    if cfg.method == "paper":
        nrm = block_normals(pts, ok, cfg.distance_threshold_m, step=1, compiled=cfg.compiled)
    else:
        nrm = block_normals(
            pts, ok, cfg.distance_threshold_m, step=cfg.normal_step_blocks, compiled=cfg.compiled
        )
        nrm = smooth_normals(nrm, cfg.normal_smoothing_blocks)
    timings["normals"] = clock.lap()

    idx_ok = np.flatnonzero(ok)
    p_ok = np.stack([c.ravel()[idx_ok] for c in pts], 1)
    n_ok = np.stack([c.ravel()[idx_ok] for c in nrm], 1)
    planes, on_plane = ransac_planes(p_ok, n_ok, (h, w), idx_ok, cfg, rng)
    active = np.zeros(h * w, bool)
    active[idx_ok[~on_plane]] = True
    active = active.reshape(h, w)
    timings["planes"] = clock.lap()
    if cfg.method != "paper":
        # normals again without the removed planes, so that an object's base cells are not bent towards the
        # table; removed cells drop out of every later test (their NaNs also switch off the far tests)
        nrm = block_normals(
            pts, active, cfg.distance_threshold_m, step=cfg.normal_step_blocks, compiled=cfg.compiled
        )
        nrm = smooth_normals(nrm, cfg.normal_smoothing_blocks)
        ib = np.where(active, ib, np.nan).astype(np.float32)
        timings["normals"] += clock.lap()

    ah, bh = (slice(None), slice(None, -1)), (slice(None), slice(1, None))
    av, bv = (slice(None, -1), slice(None)), (slice(1, None), slice(None))
    eh, dh, ev, dv = edge_tests_all(pts, nrm, ib, cfg, compiled=cfg.compiled)
    both_h = active[ah] & active[bh]
    both_v = active[av] & active[bv]
    lab, n = _components(active, eh & both_h, ev & both_v)
    lab[~active] = 0
    weights = (share * (s * s)).ravel()
    sizes = np.bincount(lab.ravel(), weights=weights, minlength=n)
    sizes[0] = 0
    num_raw = n - 1
    if cfg.merge_fragments and cfg.method != "paper":
        # distance-connected cell pairs that join two different clusters (merging keeps the others inside)
        mh = dh & both_h & (lab[ah] != lab[bh])
        mv = dv & both_v & (lab[av] != lab[bv])
        pairs = np.concatenate(
            [np.stack([lab[ah][mh], lab[bh][mh]], 1), np.stack([lab[av][mv], lab[bv][mv]], 1)]
        )
        tiny = None
        if cfg.fragment_extent_m > 0 and len(pairs):
            touching = np.zeros(n, bool)
            touching[pairs.ravel()] = True
            sel = active & touching[lab]
            tiny = _extent(lab, pts, n, sel.ravel()) + s * np.float32(np.median(pts[2][sel])) / fx
            tiny = (tiny < cfg.fragment_extent_m) & touching
        mapping = _merge_fragments(lab, sizes, pairs, cfg.fragment_points, tiny)
        lab = mapping[lab]
        sizes = np.bincount(lab.ravel(), weights=weights, minlength=n)
        sizes[0] = 0
    timings["cluster"] = clock.lap()

    # size limits: pixel count and physical extent per cluster
    keep = (sizes >= cfg.min_cluster_points) & (sizes <= cfg.max_cluster_points)
    keep[0] = False
    lf = lab.ravel()
    sel = keep[lf]
    ls = lf[sel]
    ext = np.zeros(n, np.float32)
    for c in pts:
        v = c.ravel()[sel]
        lo = np.full(n, np.inf, np.float32)
        hi = np.full(n, -np.inf, np.float32)
        np.minimum.at(lo, ls, v)
        np.maximum.at(hi, ls, v)
        ext = np.maximum(ext, np.where(keep, hi - lo, 0))
    zmean = np.bincount(ls, weights=pts[2].ravel()[sel], minlength=n) / np.maximum(
        np.bincount(ls, minlength=n), 1
    )
    ext = ext + s * zmean / fx  # cell centres span one cell less than the object
    keep &= (ext >= cfg.min_extent_m) & (ext <= cfg.max_extent_m)
    if cfg.method != "paper" and cfg.support_filter and planes:
        # objects stand on the largest plane: drop clusters mostly below it (the table's edge and legs, the
        # floor around it) and clusters that never come near it (a wall far behind)
        sup = max(planes, key=lambda p: p.inliers)
        height = (
            pts[0] * sup.normal[0] + pts[1] * sup.normal[1] + pts[2] * sup.normal[2] + sup.offset
        ).ravel()
        hs = height[sel]
        mean_h = np.bincount(ls, weights=hs, minlength=n) / np.maximum(np.bincount(ls, minlength=n), 1)
        low = np.full(n, np.inf, np.float32)
        np.minimum.at(low, ls, hs.astype(np.float32))
        keep &= (mean_h > 0) & (low < cfg.support_max_gap_m)
    cand = np.flatnonzero(keep)
    order = cand[np.argsort(-sizes[cand], kind="stable")]
    truncated = max(0, len(order) - cfg.max_proposals)
    order = order[: cfg.max_proposals]
    lut = np.zeros(n, np.uint16)
    lut[order] = np.arange(1, len(order) + 1, dtype=np.uint16)
    lb = lut[lab]
    num_dropped = int(np.count_nonzero(sizes[1:] > 0)) - len(order) - truncated
    timings["filter"] = clock.lap()

    labels = _pixel_labels(z, lb, zb, s, planes, pts, fx, fy, cx, cy, cfg)
    # a label's pixels lie within one cell of its cells
    slices = []
    for sl in ndimage.find_objects(lb):
        if sl is None:
            slices.append(None)
            continue
        slices.append((slice(max(sl[0].start - 1, 0) * s, min(sl[0].stop + 1, h) * s),
                       slice(max(sl[1].start - 1, 0) * s, min(sl[1].stop + 1, w) * s)))  # fmt: skip
    timings["pixels"] = clock.lap()
    cells = {"clusters": lab, "sizes": sizes, "active": active, "kept": lb} if cfg.keep_cells else None
    return BlockResult(labels, s, planes, num_raw, max(num_dropped, 0), truncated, timings, cells, slices)


def _pixels_kernel(
    z, lb, zb, near, uniform, cell_near, s, tol, own_pref, planes, plane_thr, fx, fy, cx, cy, out
):
    """The pixel stage of `_pixel_labels` in one compiled pass over the cells near a cluster."""
    h, w = lb.shape
    for bi in range(h):
        for bj in range(w):
            if not near[bi, bj]:
                continue
            own = lb[bi, bj]
            for v in range(bi * s, bi * s + s):
                for u in range(bj * s, bj * s + s):
                    zz = z[v, u]
                    if not zz > 0:
                        continue
                    lab = 0
                    best = tol
                    if own > 0:
                        d = abs(zz - zb[bi, bj]) - own_pref
                        if d < tol:
                            lab = own
                            best = d
                    if not (uniform[bi, bj] and lab > 0):
                        for di in range(-1, 2):
                            for dj in range(-1, 2):
                                ni, nj = bi + di, bj + dj
                                if (di == 0 and dj == 0) or ni < 0 or nj < 0 or ni >= h or nj >= w:
                                    continue
                                if lb[ni, nj] > 0:
                                    d = abs(zz - zb[ni, nj])
                                    if d < best:
                                        best = d
                                        lab = lb[ni, nj]
                    if lab > 0 and cell_near[bi, bj]:
                        qx = (u - cx) / fx * zz
                        qy = (v - cy) / fy * zz
                        for k in range(planes.shape[0]):
                            if (
                                abs(qx * planes[k, 0] + qy * planes[k, 1] + zz * planes[k, 2] + planes[k, 3])
                                < plane_thr
                            ):
                                lab = 0
                                break
                    out[v, u] = lab


if HAVE_NUMBA:
    _pixels_kernel = numba.njit(cache=True, nogil=True)(_pixels_kernel)


def _pixel_labels(
    z: np.ndarray,
    lb: np.ndarray,
    zb: np.ndarray,
    s: int,
    planes: list[Plane],
    pts: tuple,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    cfg: SegmenterConfig,
) -> np.ndarray:
    """Back-project block clusters to pixels: each valid pixel in or next to a cluster's cells joins the
    cell among its own and the 8 around it whose depth it matches best (own cell preferred), so masks follow
    depth edges at pixel resolution. Pixels on a removed plane stay background even inside an object's cell
    (its base). Only pixels of cells near a cluster are touched (no full-image passes)."""
    H, W = z.shape
    h, w = lb.shape
    out = np.zeros((H, W), np.uint16)
    if not lb.any():
        return out
    tol = np.float32(cfg.distance_threshold_m)
    own_pref = np.float32(0.25) * tol  # a neighbour cell must match clearly better to win
    near = cv2.dilate((lb > 0).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # cells whose 3x3 neighbourhood is one label: their matching pixels need no neighbour search
    wp = w + 2
    lpad = np.pad(lb, 1).ravel()
    lp2 = lpad.reshape(h + 2, wp)
    uniform = np.ones((h, w), bool)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            uniform &= lp2[di : di + h, dj : dj + w] == lb
    # only cells close to a removed plane are tested per pixel
    cell_near = np.zeros((h, w), bool)
    px, py, pz = pts
    for pl in planes:
        d = np.abs(px * pl.normal[0] + py * pl.normal[1] + pz * pl.normal[2] + pl.offset)
        cell_near |= d < 3 * cfg.plane_distance_m + cfg.block_depth_std()
    cell_near = cv2.dilate(cell_near.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if cfg.compiled and HAVE_NUMBA:
        pl_arr = np.array([[*p.normal, p.offset] for p in planes], np.float64).reshape(-1, 4)
        zbf = np.where(lb > 0, zb, np.inf).astype(np.float32)
        _pixels_kernel(
            np.ascontiguousarray(z, np.float32), lb, zbf, near, uniform, cell_near, int(s), tol, own_pref,
            pl_arr, float(cfg.plane_distance_m), float(fx), float(fy), float(cx), float(cy), out,
        )  # fmt: skip
        return out
    bi, bj = np.nonzero(near)
    dy, dx = np.divmod(np.arange(s * s), s)
    v = (bi[:, None] * s + dy[None, :]).ravel()
    u = (bj[:, None] * s + dx[None, :]).ravel()
    zz = z[v, u]
    has = zz > 0
    v, u, zz = v[has], u[has], zz[has]
    bi, bj = v // s, u // s
    zpad = np.pad(np.where(lb > 0, zb, np.inf).astype(np.float32), 1, constant_values=np.inf).ravel()
    base = (bi + 1) * wp + (bj + 1)
    best = np.abs(zz - zpad[base]) - own_pref
    lab = lpad[base]
    lab[best >= tol] = 0
    look = np.flatnonzero(~(uniform[bi, bj] & (lab > 0)))
    if len(look):
        zl, bl = zz[look], base[look]
        bestl = np.minimum(best[look], tol)
        labl = lab[look]
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if di == 0 and dj == 0:
                    continue
                nb = bl + (di * wp + dj)
                dz = np.abs(zl - zpad[nb])
                better = dz < bestl
                bestl[better] = dz[better]
                labl[better] = lpad[nb[better]]
        lab[look] = labl
    if planes:
        t = np.flatnonzero((lab > 0) & cell_near[bi, bj])
        if len(t):
            zt = zz[t]
            q = np.stack([(u[t] - cx) / fx * zt, (v[t] - cy) / fy * zt, zt], 1)
            on = np.zeros(len(t), bool)
            for pl in planes:
                on |= pl.distance(q) < cfg.plane_distance_m
            lab[t[on]] = 0
    out[v, u] = lab
    return out
