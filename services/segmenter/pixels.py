"""Stage 6, pixels: cell clusters back to pixel masks. Each valid pixel in or next to a cluster's cells takes the
label of the cell (its own or one of the 8 around it) whose depth it matches, so masks follow depth edges to
the pixel; pixels on a removed plane stay background. A numba kernel and the numpy code give the same labels."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy import ndimage

from services.segmenter.cvexact import nn_offsets, nn_starts
from services.segmenter.jit import HAVE_NUMBA, njit
from services.segmenter.planes import Plane

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig


def _pixels_kernel(
    z, lb, zb, near, uniform, cell_near, s, tol, own_pref, planes, plane_thr, fx, fy, cx, cy, out
):
    """The pixel stage of `pixel_labels` in one compiled pass over the cells near a cluster."""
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


_pixels_kernel = njit(_pixels_kernel)


def _prep_kernel(lb, px, py, pz, planes, lim, near, uniform, cell_near):
    """`pixel_labels`' cell masks in two passes, as its numpy code makes them: near = a cluster cell in the
    3x3 around (cv2.dilate), uniform = the 3x3 around is all this cell's label (outside the grid: 0),
    cell_near = a cell in the 3x3 around whose centre lies within `lim` of a plane (float64 like numpy's
    float32 x float64 products). cell_near is only made for the near cells, the only ones the pixel pass
    reads (False elsewhere), and a cell's plane test only when a near cell asks for it."""
    h, w = lb.shape
    for i in range(h):
        for j in range(w):
            lab = lb[i, j]
            anyc = False
            uni = True
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    ni, nj = i + di, j + dj
                    v = lb[ni, nj] if 0 <= ni < h and 0 <= nj < w else 0
                    anyc = anyc or v > 0
                    uni = uni and v == lab
            near[i, j] = anyc
            uniform[i, j] = uni
    close = np.zeros((h, w), np.int8)  # 0: not tested yet, 1: far from every plane, 2: close to one
    for i in range(h):
        for j in range(w):
            c = False
            if near[i, j]:
                for ni in range(max(i - 1, 0), min(i + 2, h)):
                    for nj in range(max(j - 1, 0), min(j + 2, w)):
                        if close[ni, nj] == 0:
                            close[ni, nj] = 1
                            x, y, z = np.float64(px[ni, nj]), np.float64(py[ni, nj]), np.float64(pz[ni, nj])
                            for k in range(planes.shape[0]):
                                if (
                                    abs(x * planes[k, 0] + y * planes[k, 1] + z * planes[k, 2] + planes[k, 3])
                                    < lim
                                ):
                                    close[ni, nj] = 2
                                    break
                        c = c or close[ni, nj] == 2
            cell_near[i, j] = c


_prep_kernel = njit(_prep_kernel)


def pixel_labels(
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
    exempt: np.ndarray | None = None,
) -> np.ndarray:
    """Back-project block clusters to pixels: each valid pixel in or next to a cluster's cells joins the
    cell among its own and the 8 around it whose depth it matches best (own cell preferred), so masks follow
    depth edges at pixel resolution. Pixels on a removed plane stay background even inside an object's cell
    (its base), except in the `exempt` cells (h, w; low relief, relief.py). Only pixels of cells near a
    cluster are touched (no full-image passes)."""
    H, W = z.shape
    h, w = lb.shape
    out = np.zeros((H, W), np.uint16)
    if not lb.any():
        return out
    tol = np.float32(cfg.distance_threshold_m)
    own_pref = np.float32(0.25) * tol  # a neighbour cell must match clearly better to win
    lim = 3 * cfg.plane_distance_m + cfg.block_depth_std()  # cells this close to a plane test their pixels
    px, py, pz = pts
    if cfg.compiled and HAVE_NUMBA:
        pl_arr = np.array([[*p.normal, p.offset] for p in planes], np.float64).reshape(-1, 4)
        near, uniform, cell_near = (np.empty((h, w), bool) for _ in range(3))
        _prep_kernel(lb, px, py, pz, pl_arr, float(lim), near, uniform, cell_near)
        if exempt is not None:
            cell_near &= ~exempt
        zbf = np.where(lb > 0, zb, np.inf).astype(np.float32)
        _pixels_kernel(
            np.ascontiguousarray(z, np.float32), lb, zbf, near, uniform, cell_near, int(s), tol, own_pref,
            pl_arr, float(cfg.plane_distance_m), float(fx), float(fy), float(cx), float(cy), out,
        )  # fmt: skip
        return out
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
    for pl in planes:
        d = np.abs(px * pl.normal[0] + py * pl.normal[1] + pz * pl.normal[2] + pl.offset)
        cell_near |= d < lim
    cell_near = cv2.dilate(cell_near.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if exempt is not None:
        cell_near &= ~exempt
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


def _fill_flat(out, src, valid):
    """out[i] = src[i] where out has no label, src has one and the pixel has no depth (flat C arrays, valid
    as uint8: a select the compiler vectorises)."""
    n = 0
    for i in range(out.size):
        o = out[i]
        v = src[i]
        take = (o == 0) & (v > 0) & (valid[i] == 0)
        out[i] = v if take else o
        n += take
    return n


def _fill_runs(out, src, yofs, xstart, valid):
    """`_fill_flat` from src enlarged by an index map: output row i reads src row yofs[i], output columns
    xstart[c]:xstart[c + 1] read src column c; src's zero cells (most of them) are skipped whole."""
    n = 0
    for i in range(len(yofs)):
        srow = src[yofs[i]]
        for c in range(len(xstart) - 1):
            v = srow[c]
            if v == 0:
                continue
            for j in range(xstart[c], xstart[c + 1]):
                if out[i, j] == 0 and valid[i, j] == 0:
                    out[i, j] = v
                    n += 1
    return n


_fill_flat = njit(_fill_flat)
_fill_runs = njit(_fill_runs)


def fill_empty(
    out: np.ndarray, src: np.ndarray, valid: np.ndarray, size: tuple[int, int] | None = None
) -> int:
    """In place over valid's shape (the top-left of `out`, a uint16 label image): pixels without a label and
    without depth take the label of `src` (the same size, or `size` = (width, height) = valid's once
    cv2.resize(INTER_NEAREST) has enlarged it: read through that resize's index map, never built); returns
    how many did. No full-frame masks."""
    hh, ww = valid.shape
    if HAVE_NUMBA and out.flags.c_contiguous and (size is not None or out.shape == valid.shape):
        v8 = np.ascontiguousarray(valid).view(np.uint8)
        if size is None:
            return int(_fill_flat(out.reshape(-1), np.ascontiguousarray(src).reshape(-1), v8.reshape(-1)))
        yofs = nn_offsets(src.shape[0], size[1])
        xstart = nn_starts(src.shape[1], size[0])
        return int(_fill_runs(out, np.ascontiguousarray(src), yofs, xstart, v8))
    if size is not None:
        src = cv2.resize(src, size, interpolation=cv2.INTER_NEAREST)
    region = out[:hh, :ww]
    m = (region == 0) & ~valid & (src > 0)
    region[m] = src[m]
    return int(np.count_nonzero(m))


def warm_up() -> None:
    """Compile (or load from numba's cache) `fill_empty`'s kernels and the cell masks' one."""
    if not HAVE_NUMBA:
        return
    lb, f, b = np.ones((2, 2), np.uint16), np.zeros((2, 2), np.float32), np.empty((2, 2), bool)
    _prep_kernel(lb, f, f, f, np.zeros((1, 4)), 0.1, b, b.copy(), b.copy())
    a = np.zeros((2, 2), np.uint16)
    fill_empty(a, a + 1, np.zeros((2, 2), bool))
    fill_empty(a, a[:1, :1] + 1, np.zeros((2, 2), bool), (2, 2))


def label_windows(lb: np.ndarray, s: int) -> list[tuple[slice, slice] | None]:
    """Per label of the cell labels `lb`: the pixel window that holds its mask (its cells, one cell around)."""
    h, w = lb.shape
    slices: list[tuple[slice, slice] | None] = []
    for sl in ndimage.find_objects(lb):
        if sl is None:
            slices.append(None)
            continue
        slices.append((slice(max(sl[0].start - 1, 0) * s, min(sl[0].stop + 1, h) * s),
                       slice(max(sl[1].start - 1, 0) * s, min(sl[1].stop + 1, w) * s)))  # fmt: skip
    return slices
