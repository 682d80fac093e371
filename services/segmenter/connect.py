"""Stage 4, connect: which neighbouring cells are connectable.

The paper's rule, on every horizontal and vertical pair of cells (k, k+1)::

    C = C_d AND (C_s OR C_c)
    C_d: |p_k+1 - p_k| < sigma_d        (3D distance of the cell centres)
    C_s: angle(n_k, n_k+1) < sigma_s    (shape: normals agree)
    C_c: |I_k+1 - I_k| < sigma_c        (colour: intensities agree)

The refined rule keeps C_d and replaces the two cues (see `refined_rule`): every cue must also hold across the
pair (between k-1 and k+2, where a crease blurred over a cell or two is seen whole), the shape cue links only
cells that are not on a crease, a convex crease (LCCP-style, with a sanity test) connects up to a larger
angle, and colour alone connects only nearly aligned surfaces.

Each rule has a numpy version (per axis, on shifted arrays) and a numba kernel (both axes in one pass) with
the same results; `paper_links` / `refined_links` pick the kernel when numba is installed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from services.segmenter.jit import HAVE_NUMBA, njit
from services.segmenter.normals import _alike, alike

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig

# the paper's connectability thresholds (SegmenterConfig's defaults)
SIGMA_D_M = 0.02  # sigma_d: distance between neighbouring cell centres, metres
SIGMA_S_DEG = 10.0  # sigma_s: angle between their normals, degrees
SIGMA_C = 8.0  # sigma_c: difference of their intensities, 0-255


def paper_rule(c_d, c_s, c_c):  # noqa: ANN001, ANN201 - bool arrays in numpy, bools in the kernel
    """The paper's connectability: C = C_d AND (C_s OR C_c)."""
    return c_d & (c_s | c_c)


def refined_rule(c_d, c_s, c_convex, c_colour):  # noqa: ANN001, ANN201
    """The refined connectability: C = C_d AND (C_s' OR C_convex OR C_colour'), where C_s' is C_s held across
    the pair too and between cells off a crease, C_convex a convex crease up to `convex_max_angle_deg`, and
    C_colour' is C_c held across the pair too, between surfaces within `colour_max_angle_deg`."""
    return c_d & (c_s | c_convex | c_colour)


_paper_rule = njit(paper_rule)  # the same predicates, callable from the kernels
_refined_rule = njit(refined_rule)


def _pair_slices(axis: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    if axis == 1:
        return (slice(None), slice(None, -1)), (slice(None), slice(1, None))
    return (slice(None, -1), slice(None)), (slice(1, None), slice(None))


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
            a, b = _pair_slices(axis)
            near = sum((c[b] - c[a]) ** 2 for c in pts) < lim2
            bent = near & ~(sum(c[a] * c[b] for c in nrm) > cos_s)
            flat[a] &= ~bent
            flat[b] &= ~bent
    return flat


def _paper_cues(pts: tuple, nrm: tuple, inten: np.ndarray, axis: int, cfg: SegmenterConfig) -> tuple:
    """C_d, C_s, C_c of every pair along `axis` (numpy), with the differences the refined rule reuses."""
    a, b = _pair_slices(axis)
    dx, dy, dz = (c[b] - c[a] for c in pts)
    dist2 = dx * dx + dy * dy + dz * dz
    c_d = dist2 < np.float32(cfg.distance_threshold_m**2)
    cos_s = np.float32(np.cos(np.deg2rad(cfg.normal_angle_deg)))
    with np.errstate(invalid="ignore"):
        cos = sum(c[a] * c[b] for c in nrm)
        c_s = cos > cos_s
        di = np.abs(inten[b] - inten[a])
        c_c = di < cfg.intensity_threshold
    return c_d, c_s, c_c, (dx, dy, dz), cos, di


def _paper_edges(pts: tuple, nrm: tuple, inten: np.ndarray, axis: int, cfg: SegmenterConfig) -> tuple:
    """(connected, distance-ok) of every pair along `axis` by the paper's rule (numpy)."""
    c_d, c_s, c_c, *_ = _paper_cues(pts, nrm, inten, axis, cfg)
    return paper_rule(c_d, c_s, c_c), c_d


def _refined_edges(
    pts: tuple,
    nrm: tuple,
    inten: np.ndarray,
    axis: int,
    cfg: SegmenterConfig,
    flat: np.ndarray | None,
    grazing: float = 0.0,
) -> tuple:
    """(connected, distance-ok) of every pair along `axis` by the refined rule (numpy)."""
    n = pts[0].shape[axis] - 1
    a, b = _pair_slices(axis)
    c_d, c_s, c_c, (dx, dy, dz), cos, di = _paper_cues(pts, nrm, inten, axis, cfg)
    cos_s = np.float32(np.cos(np.deg2rad(cfg.normal_angle_deg)))
    with np.errstate(invalid="ignore"):
        # Normals blur a crease over a cell or two, so that a chain of small steps can bridge two touching
        # objects; every cue is also tested between the cells one further out on either side (k-1 and k+2),
        # where the crease is seen whole, and must hold on both spans.
        fa = [_shifted(c, axis, -1, n) for c in nrm]
        fb = [_shifted(c, axis, 2, n) for c in nrm]
        pa = [_shifted(c, axis, -1, n) for c in pts]
        pb = [_shifted(c, axis, 2, n) for c in pts]
        if grazing > 1:  # a step too long for C_d between two alike ones: a grazing surface
            glim = np.float32(grazing * cfg.distance_threshold_m)
            step_k = np.sqrt(dx * dx + dy * dy + dz * dz)
            step_a = np.sqrt(sum((c[a] - x) ** 2 for c, x in zip(pts, pa, strict=False)))
            step_b = np.sqrt(sum((x - c[b]) ** 2 for c, x in zip(pts, pb, strict=False)))
            outer = (pa[2] > 0) & (pb[2] > 0)
            c_d = c_d | (outer & alike(step_k, step_a, glim) & alike(step_k, step_b, glim))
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
        conn = refined_rule(c_d, c_s, c_convex, c_colour)
        if cfg.colour_cut_threshold > 0:
            conn &= np.maximum(di, di_f) < cfg.colour_cut_threshold
        return conn, c_d


def _paper_kernel(px, py, pz, nx, ny, nz, inten, sd2, cos_s, sig_c, eh, dh, ev, dv):  # noqa: ANN001
    """`_paper_edges` for both axes in one compiled pass."""
    h, w = px.shape
    for i in range(h):
        for j in range(w):
            for axis in range(2):
                if axis == 1:
                    if j + 1 >= w:
                        continue
                    i2, j2 = i, j + 1
                else:
                    if i + 1 >= h:
                        continue
                    i2, j2 = i + 1, j
                dx = px[i2, j2] - px[i, j]
                dy = py[i2, j2] - py[i, j]
                dz = pz[i2, j2] - pz[i, j]
                c_d = dx * dx + dy * dy + dz * dz < sd2
                c_s = nx[i, j] * nx[i2, j2] + ny[i, j] * ny[i2, j2] + nz[i, j] * nz[i2, j2] > cos_s
                c_c = abs(inten[i2, j2] - inten[i, j]) < sig_c
                conn = _paper_rule(c_d, c_s, c_c)
                if axis == 1:
                    eh[i, j] = conn
                    dh[i, j] = c_d
                else:
                    ev[i, j] = conn
                    dv[i, j] = c_d


_paper_kernel = njit(_paper_kernel)


def _refined_kernel(px, py, pz, nx, ny, nz, inten, act, flat_only, sd2, cos_s, sig_c, cos_convex, cos_colour,
                    sanity, colour_cut, far_lim2, glim, eh, dh, ev, dv):  # noqa: ANN001  # fmt: skip
    """`_refined_edges` (with `flat_cells` when `flat_only`) for both axes in one compiled pass; pairs with a
    cell outside `act` are left False (flat_cells still sees every pair with an active cell: a cell's
    neighbours decide it)."""
    h, w = px.shape
    flat = np.ones((h, w), np.bool_)
    if flat_only:
        for i in range(h):
            for j in range(w):
                if not np.isfinite(nx[i, j]):
                    flat[i, j] = False
        for i in range(h):
            for j in range(w):
                for axis in range(2):
                    i2, j2 = (i, j + 1) if axis == 1 else (i + 1, j)
                    if i2 >= h or j2 >= w or not (act[i, j] or act[i2, j2]):  # (flat is read on active pairs)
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
                if not (act[i, j] and act[i2, j2]):
                    continue
                dx = px[i2, j2] - px[i, j]
                dy = py[i2, j2] - py[i, j]
                dz = pz[i2, j2] - pz[i, j]
                d2 = dx * dx + dy * dy + dz * dz
                c_d = d2 < sd2
                if not c_d and glim > 0 and 0 <= ia < h and 0 <= ja < w and 0 <= ib < h and 0 <= jb < w:
                    if pz[ia, ja] > 0 and pz[ib, jb] > 0:
                        sa = np.sqrt((px[i, j] - px[ia, ja]) ** 2 + (py[i, j] - py[ia, ja]) ** 2
                                     + (pz[i, j] - pz[ia, ja]) ** 2)  # fmt: skip
                        sb = np.sqrt((px[ib, jb] - px[i2, j2]) ** 2 + (py[ib, jb] - py[i2, j2]) ** 2
                                     + (pz[ib, jb] - pz[i2, j2]) ** 2)  # fmt: skip
                        sk = np.sqrt(d2)
                        c_d = _alike(sk, sa, glim) and _alike(sk, sb, glim)
                cos = nx[i, j] * nx[i2, j2] + ny[i, j] * ny[i2, j2] + nz[i, j] * nz[i2, j2]
                c_s = cos > cos_s
                di = abs(inten[i2, j2] - inten[i, j])
                c_c = di < sig_c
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
                conn = _refined_rule(c_d, c_s, c_convex, c_colour)
                if colour_cut > 0:
                    conn = conn and max(di, di_f) < colour_cut
                if axis == 1:
                    eh[i, j] = conn
                    dh[i, j] = c_d
                else:
                    ev[i, j] = conn
                    dv[i, j] = c_d


_refined_kernel = njit(_refined_kernel)


def _outputs(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    h, w = shape
    return (np.zeros((h, w - 1), np.bool_), np.zeros((h, w - 1), np.bool_),
            np.zeros((h - 1, w), np.bool_), np.zeros((h - 1, w), np.bool_))  # fmt: skip


def _kernel_inputs(pts: tuple, nrm: tuple, inten: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(np.ascontiguousarray(c, np.float32) for c in (*pts, *nrm, inten))


def paper_links(
    pts: tuple, nrm: tuple, inten: np.ndarray, cfg: SegmenterConfig, compiled: bool = True
) -> tuple:
    """(eh, dh, ev, dv): the paper's connectability and C_d of every horizontal and vertical cell pair."""
    if not (compiled and HAVE_NUMBA):
        return (*_paper_edges(pts, nrm, inten, 1, cfg), *_paper_edges(pts, nrm, inten, 0, cfg))
    out = _outputs(inten.shape)
    f32 = np.float32
    _paper_kernel(
        *_kernel_inputs(pts, nrm, inten),
        f32(cfg.distance_threshold_m**2),
        f32(np.cos(np.deg2rad(cfg.normal_angle_deg))),
        f32(cfg.intensity_threshold),
        *out,
    )
    return out


def refined_links(
    pts: tuple,
    nrm: tuple,
    inten: np.ndarray,
    cfg: SegmenterConfig,
    compiled: bool = True,
    grazing: float | None = None,
    active: np.ndarray | None = None,
) -> tuple:
    """(eh, dh, ev, dv): the refined connectability and C_d of every horizontal and vertical cell pair;
    `grazing` overrides `cfg.grazing_steps` (the segmenter uses it on sparse frames only). With `active`
    (h, w) the compiled pass may leave pairs with an inactive cell False: the segmenter masks them anyway."""
    g = cfg.grazing_steps if grazing is None else grazing
    if not (compiled and HAVE_NUMBA):
        flat = flat_cells(pts, nrm, cfg) if cfg.flat_links_only else None
        return (
            *_refined_edges(pts, nrm, inten, 1, cfg, flat, g),
            *_refined_edges(pts, nrm, inten, 0, cfg, flat, g),
        )
    out = _outputs(inten.shape)
    f32 = np.float32
    act = np.ones(inten.shape, np.bool_) if active is None else np.ascontiguousarray(active, np.bool_)
    _refined_kernel(
        *_kernel_inputs(pts, nrm, inten),
        act,
        cfg.flat_links_only,
        f32(cfg.distance_threshold_m**2),
        f32(np.cos(np.deg2rad(cfg.normal_angle_deg))),
        f32(cfg.intensity_threshold),
        f32(np.cos(np.deg2rad(cfg.convex_max_angle_deg))),
        f32(np.cos(np.deg2rad(cfg.colour_max_angle_deg))),
        f32(cfg.convexity_sanity),
        f32(cfg.colour_cut_threshold),
        f32((3 * cfg.distance_threshold_m) ** 2),
        f32(g * cfg.distance_threshold_m if g > 1 else 0),
        *out,
    )
    return out
