"""Segmenter core: a Frame in, a ProposalSet of boundary-aware 3D objectness proposals out (no Zenoh here).

Methods (``SegmenterConfig.method``):

- ``"paper"``: the paper's rule applied literally on ~1 cm cells: C = C_d AND (C_s OR C_c) with
  sigma_d = 2 cm, sigma_s = 10 degrees between normals, sigma_c = 8 intensity levels.
- ``"refined"`` (default): the same cells and thresholds, plus what scores better on ground truth: normals
  over a wider baseline and smoothed, convex creases connect up to a larger angle (box top to side, the
  curve of a can), colour alone connects only nearly aligned surfaces, and fragments below the size limit
  merge into their neighbour instead of being dropped.
- ``"dbscan"``: the comparison baseline, Open3D plane removal + ``cluster_dbscan`` on a voxel grid
  (services/segmenter/baseline.py), with the same proposal outputs.

``Segmenter.process`` never raises for a bad frame: it returns status "error" (bad input, named field and
value), "empty" (nothing found) or "timeout" (the per-frame budget ran out; the count is kept).
"""

from __future__ import annotations

import time
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy import ndimage

from common.masks import rle_decode
from common.messages import Frame, Proposal, ProposalSet, RLEMask
from services.segmenter.connect import SIGMA_C, SIGMA_D_M, SIGMA_S_DEG
from services.segmenter.jit import HAVE_NUMBA, njit


class SegmenterError(ValueError):
    """A frame the segmenter cannot work on; the message names the field and the value."""


class BudgetExceeded(RuntimeError):
    pass


class SegmenterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    method: Literal["paper", "refined", "dbscan"] = "refined"

    # cells ("voxels"): s x s pixel blocks about cell_size_m wide at the frame's median depth
    cell_size_m: float = Field(0.01, gt=0, description="voxel / cell size")
    block_px: int = Field(0, ge=0, le=64, description="fixed cell side in pixels; 0 = from cell_size_m")
    min_block_px: int = Field(2, ge=1, le=64)
    max_block_px: int = Field(12, ge=1, le=64)
    min_block_valid_share: float = Field(0.5, gt=0, le=1, description="share of a cell's pixels with depth")
    max_block_depth_std_m: float = Field(
        0.01, gt=0, description="cells with more depth spread are mixed (paper)"
    )
    min_depth_m: float = Field(0.1, ge=0)
    max_depth_m: float = Field(5.0, gt=0)

    # the paper's connectability thresholds (services/segmenter/connect.py)
    distance_threshold_m: float = Field(SIGMA_D_M, gt=0, description="sigma_d")
    normal_angle_deg: float = Field(SIGMA_S_DEG, gt=0, le=180, description="sigma_s: angle between normals")
    intensity_threshold: float = Field(SIGMA_C, ge=0, description="sigma_c: intensity difference, 0-255")

    # refined mode
    normal_step_blocks: int = Field(1, ge=1, le=4, description="baseline of the normal differences")
    normal_smoothing_blocks: int = Field(2, ge=0, le=5, description="box-filter radius on normals")
    convex_max_angle_deg: float = Field(90.0, ge=0, le=180, description="convex creases connect up to this")
    convexity_sanity: float = Field(
        0.5,
        ge=0,
        le=1,
        description="convex if (p2-p1).(n2-n1) > this x |p2-p1| |n2-n1| (crossing the crease)",
    )
    colour_max_angle_deg: float = Field(30.0, ge=0, le=180, description="colour-only links up to this angle")
    colour_cut_threshold: float = Field(
        0.0, ge=0, description="cut any edge with a larger intensity step; 0=off"
    )
    merge_fragments: bool = True
    refined_block_depth_std_m: float = Field(0.02, gt=0, description="the mixed-cell limit in refined mode")
    support_filter: bool = Field(True, description="keep clusters standing on the largest plane (refined)")
    support_max_gap_m: float = Field(0.25, gt=0, description="a cluster's lowest point at most this above it")
    fragment_points: int = Field(
        400, ge=0, description="clusters below this (pixels) merge into a touching neighbour"
    )
    fragment_extent_m: float = Field(
        0.08, ge=0, description="... and so do clusters whose largest side is below this"
    )
    flat_links_only: bool = Field(True, description="the shape cue links only cells that are not on a crease")

    # RANSAC plane removal
    plane_distance_m: float = Field(0.01, gt=0, description="inlier distance")
    plane_normal_angle_deg: float = Field(25.0, gt=0, le=90, description="inlier normal agreement")
    plane_min_share: float = Field(0.12, gt=0, le=1, description="remove planes while one holds this share")
    max_planes: int = Field(3, ge=0, le=20)
    ransac_iterations: int = Field(64, ge=1, le=100000)
    ransac_sample_points: int = Field(600, ge=10)
    ransac_refits: int = Field(1, ge=0, le=5, description="least-squares refits of the best hypothesis")

    # cluster size limits
    min_cluster_points: int = Field(150, ge=1, description="pixels with depth")
    max_cluster_points: int = Field(2_000_000, ge=1)
    min_extent_m: float = Field(0.02, ge=0, description="largest side at least this")
    max_extent_m: float = Field(0.8, gt=0, description="largest side at most this")
    max_proposals: int = Field(100, ge=1, le=65000)

    # outputs
    crop_size: int = Field(224, ge=8, le=2048)
    crop_margin: float = Field(0.1, ge=0, le=2, description="context around the box, share of its side")
    max_points_per_proposal: int = Field(2000, ge=1)
    hole_close_px: int = Field(5, ge=0, le=63, description="closing kernel for small mask holes")

    # dbscan baseline
    dbscan_voxel_m: float = Field(0.01, gt=0)
    dbscan_min_points: int = Field(5, ge=1)
    dbscan_plane_sample: int = Field(50000, ge=100, description="points the baseline's plane RANSAC sees")

    compiled: bool = Field(True, description="use the numba edge kernel when numba is installed")
    keep_cells: bool = Field(False, description="keep per-cell arrays in the block result (inspection)")
    time_budget_ms: float = Field(1000.0, gt=0, description="per frame; past it the frame is a timeout")
    seed: int = 0

    @model_validator(mode="after")
    def _check(self) -> SegmenterConfig:
        if self.min_block_px > self.max_block_px:
            raise ValueError(f"min_block_px={self.min_block_px} is above max_block_px={self.max_block_px}")
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError(f"min_depth_m={self.min_depth_m} must be below max_depth_m={self.max_depth_m}")
        if self.min_extent_m >= self.max_extent_m:
            raise ValueError(
                f"min_extent_m={self.min_extent_m} must be below max_extent_m={self.max_extent_m}"
            )
        return self

    def block_depth_std(self) -> float:
        return self.refined_block_depth_std_m if self.method == "refined" else self.max_block_depth_std_m

    @classmethod
    def paper(cls, **kw) -> SegmenterConfig:
        return cls(method="paper", **kw)


class Clock:
    """Stage timer with a deadline: `lap()` returns ms since the last lap and raises past the budget."""

    def __init__(self, budget_ms: float):
        self.t0 = self.last = time.perf_counter()
        self.budget_s = budget_ms / 1000.0

    def lap(self) -> float:
        now = time.perf_counter()
        dt = (now - self.last) * 1000.0
        self.last = now
        self.check()
        return dt

    def check(self) -> None:
        if time.perf_counter() - self.t0 > self.budget_s:
            raise BudgetExceeded(f"time budget of {self.budget_s * 1000:.0f} ms exceeded")

    def total(self) -> float:
        return (time.perf_counter() - self.t0) * 1000.0


def validate_frame(frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check a frame; returns (rgb uint8, depth in metres float32 with 0 = no reading, valid mask)."""
    color, depth = frame.color, frame.depth
    if not isinstance(color, np.ndarray) or color.ndim != 3 or color.shape[2] != 3:
        raise SegmenterError(f"color: expected an (H, W, 3) array, got shape {getattr(color, 'shape', None)}")
    if color.dtype != np.uint8:
        raise SegmenterError(f"color: expected uint8, got {color.dtype}")
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise SegmenterError(f"depth: expected an (H, W) array, got shape {getattr(depth, 'shape', None)}")
    if depth.shape != color.shape[:2]:
        raise SegmenterError(
            f"depth: size {depth.shape[1]}x{depth.shape[0]} does not match color {color.shape[1]}x{color.shape[0]}"
        )
    h, w = depth.shape
    if h < 8 or w < 8:
        raise SegmenterError(f"depth: image {w}x{h} is too small (need at least 8x8)")
    intr = frame.intrinsics
    if (intr.width, intr.height) != (w, h):
        raise SegmenterError(f"intrinsics: size {intr.width}x{intr.height} does not match the image {w}x{h}")
    # a pinhole with a field of view between about 1 and 170 degrees, principal point near the image
    for name, f, size in (("fx", intr.fx, w), ("fy", intr.fy, h)):
        if not (
            np.isfinite(f)
            and size / (2 * np.tan(np.deg2rad(85))) <= f <= size / (2 * np.tan(np.deg2rad(0.5)))
        ):
            raise SegmenterError(f"intrinsics.{name}: {f} is not a plausible focal length for {size} pixels")
    if not 0.2 <= intr.fx / intr.fy <= 5:
        raise SegmenterError(f"intrinsics: fx/fy = {intr.fx / intr.fy:.3g} is implausible")
    if not (-w <= intr.cx <= 2 * w and -h <= intr.cy <= 2 * h):
        raise SegmenterError(
            f"intrinsics: principal point ({intr.cx}, {intr.cy}) is far outside the {w}x{h} image"
        )
    if not (1e-6 <= frame.depth_scale <= 10):
        raise SegmenterError(f"depth_scale: {frame.depth_scale} m per unit is implausible")
    if depth.dtype == np.uint16:
        z = depth.astype(np.float32) * np.float32(frame.depth_scale)
    elif depth.dtype.kind in "fiu":
        z = depth.astype(np.float32) * np.float32(frame.depth_scale)
        z[~np.isfinite(z) | (z < 0)] = 0  # NaN / inf / negative readings are "no reading"
    else:
        raise SegmenterError(f"depth: expected uint16 (or a numeric array), got {depth.dtype}")
    return color, z, z > 0


def _rle_kernel(crop, y0, x0, h, w, out):
    """`_rle_from_crop` in one pass over the crop only: the zeros around it are added as whole runs."""
    ch, cw = crop.shape
    n = 0
    cur = False  # value of the run being counted (COCO starts with zeros)
    run = x0 * h  # the columns left of the crop
    below = h - y0 - ch
    for j in range(cw):
        if y0 > 0:
            if cur:
                out[n] = run
                n += 1
                run = 0
                cur = False
            run += y0
        for i in range(ch):
            v = crop[i, j]
            if v != cur:
                out[n] = run
                n += 1
                run = 0
                cur = v
            run += 1
        if below > 0:
            if cur:
                out[n] = run
                n += 1
                run = 0
                cur = False
            run += below
    right = (w - x0 - cw) * h
    if right > 0:
        if cur:
            out[n] = run
            n += 1
            run = 0
        run += right
    out[n] = run
    return n + 1


_rle_kernel = njit(_rle_kernel)


def _close_gaps(m0, closed, lc, zc, kern, tol, m, bbox):
    """The hole closing's depth test in one pass: `m` = m0 | (gap & fits), gap = closed, not in the cluster
    and in no other (lc == 0); fits = no depth, or a depth within tol of the min / max cluster depth under the
    kernel (as the dilate / erode of the numpy path: out-of-window pixels do not count, non-cluster pixels
    never win). `bbox` gets m's tight box (y0, y1, x0, x1) in the window."""
    h, w = m0.shape
    kh, kw = kern.shape
    ay, ax = kh // 2, kw // 2
    y0, y1, x0, x1 = h, -1, w, -1
    for i in range(h):
        for j in range(w):
            v = m0[i, j]
            if not v and closed[i, j] and lc[i, j] == 0:
                z = zc[i, j]
                if z == 0:
                    v = True
                else:
                    hi = np.float32(0)
                    lo = np.float32(np.inf)
                    for a in range(kh):
                        y = i + a - ay
                        if y < 0 or y >= h:
                            continue
                        for b in range(kw):
                            x = j + b - ax
                            if x < 0 or x >= w or not kern[a, b] or not m0[y, x]:
                                continue
                            hi = max(hi, zc[y, x])
                            lo = min(lo, zc[y, x])
                    v = z >= lo - tol and z <= hi + tol
            m[i, j] = v
            if v:
                y0 = min(y0, i)
                y1 = max(y1, i)
                x0 = min(x0, j)
                x1 = max(x1, j)
    bbox[0], bbox[1], bbox[2], bbox[3] = y0, y1 + 1, x0, x1 + 1


_close_gaps = njit(_close_gaps)


def _cluster_points(m0, zc, colf, rowf, buf, lohi):
    """The cluster's pixels with depth as 3D points, row-major like boolean indexing, into buf[0..2, :n],
    with their min (lohi[0]) and max (lohi[1]); returns n."""
    n = 0
    for c in range(3):
        lohi[0, c] = np.inf
        lohi[1, c] = -np.inf
    h, w = m0.shape
    for i in range(h):
        for j in range(w):
            z = zc[i, j]
            if not m0[i, j] or not z > 0:
                continue
            p0 = colf[j] * z
            p1 = rowf[i] * z
            buf[0, n] = p0
            buf[1, n] = p1
            buf[2, n] = z
            n += 1
            lohi[0, 0] = min(lohi[0, 0], p0)
            lohi[1, 0] = max(lohi[1, 0], p0)
            lohi[0, 1] = min(lohi[0, 1], p1)
            lohi[1, 1] = max(lohi[1, 1], p1)
            lohi[0, 2] = min(lohi[0, 2], z)
            lohi[1, 2] = max(lohi[1, 2], z)
    return n


_cluster_points = njit(_cluster_points)


def _rle_from_crop(crop: np.ndarray, y0: int, x0: int, h: int, w: int, compiled: bool = True) -> RLEMask:
    """COCO column-major RLE of a full-image mask that is zero outside the crop (cheap for small crops)."""
    if compiled and HAVE_NUMBA:
        ch, cw = crop.shape
        out = np.empty(ch * cw + 2 * cw + 2, np.uint32)  # at most one run per pixel + the gaps around
        n = _rle_kernel(crop, y0, x0, h, w, out)
        return RLEMask(size=(h, w), counts=out[:n].copy())
    ch, cw = crop.shape
    cols = np.zeros((cw, h), bool)
    cols[:, y0 : y0 + ch] = crop.T
    flat = cols.ravel()
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], change, [flat.size]))
    runs = np.diff(bounds).astype(np.int64)
    if flat[0]:
        runs = np.concatenate(([0], runs))
    runs[0] += x0 * h
    if len(runs) % 2 == 1:  # ends in zeros
        runs[-1] += (w - x0 - cw) * h
    elif (w - x0 - cw) > 0:
        runs = np.concatenate((runs, [(w - x0 - cw) * h]))
    return RLEMask(size=(h, w), counts=runs.astype(np.uint32))


def _square_crop(img: np.ndarray, cy: float, cx: float, side: int) -> np.ndarray:
    """A side x side window centred on (cy, cx), zero-padded where it leaves the image."""
    h, w = img.shape[:2]
    y0, x0 = int(round(cy - side / 2)), int(round(cx - side / 2))
    out = np.zeros((side, side) + img.shape[2:], img.dtype)
    sy0, sx0 = max(y0, 0), max(x0, 0)
    sy1, sx1 = min(y0 + side, h), min(x0 + side, w)
    if sy1 > sy0 and sx1 > sx0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def build_proposals(
    labels: np.ndarray,
    frame: Frame,
    z: np.ndarray,
    cfg: SegmenterConfig,
    clock: Clock,
    rng: np.random.Generator,
    slices: list | None = None,
) -> list[Proposal]:
    """Proposals from a pixel label image (1..K): closed masks, boxes, 3D stats, crops, RLE, points.

    `slices` (optional): per label a window holding its pixels (else found with ndimage.find_objects)."""
    H, W = labels.shape
    intr = frame.intrinsics
    color = frame.color
    depth = frame.depth if frame.depth.dtype == np.uint16 else _as_u16(z, frame)
    if slices is None:
        slices = ndimage.find_objects(labels)
    k = cfg.hole_close_px
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)) if k >= 2 else None
    pad = k
    compiled = cfg.compiled and HAVE_NUMBA
    bbox = np.empty(4, np.int64)
    # pixel column / row -> x/z, y/z (float32, computed once per frame; slices give the window's values)
    colf_all = (np.arange(0, W, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    rowf_all = (np.arange(0, H, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    out: list[Proposal] = []
    S = cfg.crop_size
    for lab, sl in enumerate(slices, start=1):
        if sl is None:
            continue
        clock.check()
        y0, y1 = max(sl[0].start - pad, 0), min(sl[0].stop + pad, H)
        x0, x1 = max(sl[1].start - pad, 0), min(sl[1].stop + pad, W)
        lc = labels[y0:y1, x0:x1]
        m0 = lc == lab
        zc = z[y0:y1, x0:x1]
        m = m0
        have_bbox = False  # the tight box of m from the compiled hole closing
        if kernel is not None:
            # close small holes: a gap pixel joins when it has no depth or a depth within sigma_d of the
            # cluster's depths around it, and belongs to no other cluster (the background stays out)
            # (bool <-> uint8 views, no copies; the min filter is an erosion: equal to -dilate(-z) wherever
            # `gap` holds, as every gap pixel has a cluster pixel under the kernel)
            closed = cv2.morphologyEx(m0.view(np.uint8), cv2.MORPH_CLOSE, kernel).view(bool)
            if compiled:
                m = np.empty_like(m0)
                _close_gaps(m0, closed, lc, zc, kernel, np.float32(cfg.distance_threshold_m), m, bbox)
                have_bbox = True
            elif (gap := np.greater(closed, m0) & (lc == 0)).any():
                zmax = cv2.dilate(np.where(m0, zc, np.float32(0)), kernel)
                zmin = cv2.erode(np.where(m0, zc, np.float32(np.inf)), kernel)
                tol = cfg.distance_threshold_m
                fits = (zc == 0) | ((zc >= zmin - tol) & (zc <= zmax + tol))
                m = m0 | (gap & fits)
        # 3D statistics from the clustered pixels only (not the closed-in ones), on 1-D float32 arrays
        colf, rowf = colf_all[x0:x1], rowf_all[y0:y1]
        if compiled:
            buf = np.empty((3, m0.size), np.float32)
            lohi = np.empty((2, 3), np.float32)
            n_sel = _cluster_points(m0, zc, colf, rowf, buf, lohi)
            if n_sel < cfg.min_cluster_points:
                continue
            xx, yy, zz = buf[0, :n_sel], buf[1, :n_sel], buf[2, :n_sel]
            lo, hi = lohi[0], lohi[1]
        else:
            sel = m0 & (zc > 0)
            zz = zc[sel]
            if len(zz) < cfg.min_cluster_points:
                continue
            xx = np.broadcast_to(colf[None, :], sel.shape)[sel] * zz
            yy = np.broadcast_to(rowf[:, None], sel.shape)[sel] * zz
            lo = np.array([xx.min(), yy.min(), zz.min()], np.float32)
            hi = np.array([xx.max(), yy.max(), zz.max()], np.float32)
        ext = hi - lo
        if ext.max() < cfg.min_extent_m or ext.max() > cfg.max_extent_m:
            continue
        if have_bbox:
            by0, by1, bx0, bx1 = (int(v) for v in bbox)
        else:
            rows = np.flatnonzero(m.any(1))
            colsx = np.flatnonzero(m.any(0))
            by0, by1 = int(rows[0]), int(rows[-1]) + 1
            bx0, bx1 = int(colsx[0]), int(colsx[-1]) + 1
        mtight = m[by0:by1, bx0:bx1]
        box = (x0 + bx0, y0 + by0, x0 + bx1, y0 + by1)
        rle = _rle_from_crop(mtight, box[1], box[0], H, W, compiled)
        # crops centred on the box, mask applied
        side = max(int(round(max(box[2] - box[0], box[3] - box[1]) * (1 + 2 * cfg.crop_margin))), 2)
        ccy, ccx = (box[1] + box[3]) / 2, (box[0] + box[2]) / 2
        mwin = _square_crop_mask(mtight, box, ccy, ccx, side)
        rgbw = _square_crop(color, ccy, ccx, side)
        rgbw = cv2.bitwise_and(rgbw, rgbw, mask=mwin)
        depw = _square_crop(depth, ccy, ccx, side)
        depw = cv2.bitwise_and(depw, depw, mask=mwin)
        rgb_crop = cv2.resize(rgbw, (S, S), interpolation=cv2.INTER_AREA if side > S else cv2.INTER_LINEAR)
        depth_crop = cv2.resize(depw, (S, S), interpolation=cv2.INTER_NEAREST)
        n_pts = len(zz)
        if n_pts > cfg.max_points_per_proposal:  # an even spread over the mask, deterministic
            take = np.linspace(0, n_pts - 1, cfg.max_points_per_proposal).astype(np.int64)
            pts_s = np.stack([xx[take], yy[take], zz[take]], 1)
        else:
            pts_s = np.stack([xx, yy, zz], 1)
        idx = len(out)
        out.append(
            Proposal(
                proposal_id=f"{frame.camera_id}/{frame.video}/{frame.seq}/{idx}",
                index=idx,
                box=box,
                mask=rle,
                centroid=(float(xx.mean()), float(yy.mean()), float(zz.mean())),
                extent=tuple(float(e) for e in ext),
                num_points=int(n_pts),
                rgb_crop=np.ascontiguousarray(rgb_crop, dtype=np.uint8),
                depth_crop=np.ascontiguousarray(depth_crop, dtype=np.uint16),
                points=np.ascontiguousarray(pts_s, dtype=np.float32),
            )
        )
    return out


def _as_u16(z: np.ndarray, frame: Frame) -> np.ndarray:
    return np.clip(np.round(z / frame.depth_scale), 0, 65535).astype(np.uint16)


def _square_crop_mask(mtight: np.ndarray, box: tuple, cy: float, cx: float, side: int) -> np.ndarray:
    """The tight mask placed in the same square window as `_square_crop` (without a full-image mask)."""
    y0, x0 = int(round(cy - side / 2)), int(round(cx - side / 2))
    out = np.zeros((side, side), np.uint8)
    ty, tx = box[1] - y0, box[0] - x0
    hh, ww = mtight.shape
    sy0, sx0 = max(ty, 0), max(tx, 0)
    sy1, sx1 = min(ty + hh, side), min(tx + ww, side)
    if sy1 > sy0 and sx1 > sx0:
        out[sy0:sy1, sx0:sx1] = mtight[sy0 - ty : sy1 - ty, sx0 - tx : sx1 - tx]
    return out


def labels_from_proposals(pset: ProposalSet) -> np.ndarray:
    """(H, W) int32 instance map from a ProposalSet (proposal index + 1; later proposals never overwrite)."""
    h, w = pset.image_size
    out = np.zeros((h, w), np.int32)
    for p in pset.proposals:
        m = rle_decode(p.mask) & (out == 0)
        out[m] = p.index + 1
    return out


class Segmenter:
    """Stateless per frame apart from counters; safe to call from one thread."""

    def __init__(self, config: SegmenterConfig | None = None, warm_up: bool = True):
        self.config = config or SegmenterConfig()
        self.counters = {"frames": 0, "ok": 0, "empty": 0, "error": 0, "timeout": 0}
        if warm_up and self.config.compiled:  # (the proposal kernels serve the dbscan baseline too)
            from services.segmenter.conditional import warm_up_kernels

            warm_up_kernels()  # compile (or load from numba's cache) before the first frame's budget starts

    def process(self, frame: Frame) -> ProposalSet:
        cfg = self.config
        clock = Clock(cfg.time_budget_ms)
        self.counters["frames"] += 1
        try:
            shape = tuple(int(x) for x in np.shape(frame.depth)[:2])
            image_size = shape if len(shape) == 2 else (0, 0)
        except Exception:  # noqa: BLE001
            image_size = (0, 0)
        pset = ProposalSet(
            camera_id=frame.camera_id,
            seq=frame.seq,
            frame_stamp=frame.stamp,
            video=frame.video,
            frame_index=frame.frame_index,
            image_size=image_size,
            intrinsics=frame.intrinsics,
            pose=frame.pose,
            depth_scale=frame.depth_scale,
            method=cfg.method,
        )
        timings: dict[str, float] = {}
        try:
            color, z, valid = validate_frame(frame)
            timings["validate"] = clock.lap()
            if not valid.any():
                return self._finish(pset, "empty", "depth: no valid reading in the frame", timings, clock)
            rng = np.random.default_rng([cfg.seed, frame.seq])
            intr = frame.intrinsics
            if cfg.method == "dbscan":
                from services.segmenter.baseline import segment_dbscan

                labels, info = segment_dbscan(z, valid, intr, cfg, clock)
                slices = None
                timings.update(info.pop("timings_ms"))
            else:
                from services.segmenter.conditional import segment_blocks

                res = segment_blocks(z, valid, color, intr.fx, intr.fy, intr.cx, intr.cy, cfg, rng, clock)
                labels, slices = res.labels, res.slices
                timings.update(res.timings_ms)
                info = {"planes": len(res.planes), "truncated": res.num_truncated, "block_px": res.block}
            pset.proposals = build_proposals(labels, frame, z, cfg, clock, rng, slices)
            timings["proposals"] = clock.lap()
            msg = ""
            if info.get("truncated"):
                msg = f"kept the {cfg.max_proposals} largest clusters, {info['truncated']} more over max_proposals"
            status = "ok" if pset.proposals else "empty"
            if status == "empty" and not msg:
                msg = f"no cluster within the size limits ({info.get('planes', 0)} planes removed)"
            return self._finish(pset, status, msg, timings, clock)
        except BudgetExceeded as e:
            pset.proposals = []
            return self._finish(pset, "timeout", str(e), timings, clock)
        except SegmenterError as e:
            return self._finish(pset, "error", str(e), timings, clock)
        except Exception as e:  # noqa: BLE001  (the service must survive any frame)
            return self._finish(pset, "error", f"{type(e).__name__}: {e}", timings, clock)

    def _finish(self, pset: ProposalSet, status: str, msg: str, timings: dict, clock: Clock) -> ProposalSet:
        timings["total"] = clock.total()
        pset.timings_ms = {k: round(float(v), 3) for k, v in timings.items()}
        pset.status = status
        pset.error = msg
        self.counters[status] += 1
        return pset
