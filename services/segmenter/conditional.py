"""The paper's conditional clustering on an organised image grid (numpy + OpenCV, no KD-tree, no Zenoh).

Cells are s x s pixel blocks whose side is about `cell_size_m` at the frame's median depth: a block holds
the mean 3D point, intensity and normal of its pixels, and its four grid neighbours are the voxel
neighbours of the paper. Stages:

1. block statistics by area resizing (means of z, z^2, intensity over valid pixels; blocks that straddle a
   depth edge are marked mixed and left to the pixel stage);
2. normals from neighbouring-block differences (one-sided across depth jumps), smoothed in "refined" mode;
3. RANSAC plane removal: hypotheses from random triplets scored in one matrix product on a sample,
   refitted by least squares, repeated while a plane holds `plane_min_share` of the blocks;
4. the connectability test on every horizontal and vertical block pair and connected components with
   OpenCV on a (2h-1, 2w-1) node/edge image (exactly the components of the block graph);
5. fragments and size limits, then pixel masks: each valid pixel takes the label of the block (its own or
   one of the 8 around it) whose depth it matches, so masks follow depth edges to the pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig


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


def block_normals(pts: np.ndarray, ok: np.ndarray, jump_m: float, step: int = 1) -> np.ndarray:
    """Normals from differences to neighbouring blocks; one-sided where the other side is a depth jump."""
    h, w, _ = pts.shape
    nan = np.float32(np.nan)

    def tangent(axis: int) -> np.ndarray:
        fwd = np.full_like(pts, nan)
        bwd = np.full_like(pts, nan)
        if axis == 1:
            fwd[:, :-step] = pts[:, step:] - pts[:, :-step]
            bwd[:, step:] = pts[:, step:] - pts[:, :-step]
            okf = np.zeros_like(ok)
            okb = np.zeros_like(ok)
            okf[:, :-step] = ok[:, step:] & ok[:, :-step]
            okb[:, step:] = okf[:, :-step]
        else:
            fwd[:-step] = pts[step:] - pts[:-step]
            bwd[step:] = pts[step:] - pts[:-step]
            okf = np.zeros_like(ok)
            okb = np.zeros_like(ok)
            okf[:-step] = ok[step:] & ok[:-step]
            okb[step:] = okf[:-step]
        lim = jump_m * step
        okf &= np.abs(fwd[..., 2]) < lim
        okb &= np.abs(bwd[..., 2]) < lim
        both = (okf & okb)[..., None]
        return np.where(both, fwd + bwd, np.where(okf[..., None], fwd, np.where(okb[..., None], bwd, nan)))

    tx, ty = tangent(1), tangent(0)
    n = np.cross(ty, tx)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    # orient towards the camera at the origin
    flip = (n * pts).sum(-1) > 0
    n[flip] *= -1
    n[~ok] = nan
    return n.astype(np.float32)


def smooth_normals(n: np.ndarray, radius: int) -> np.ndarray:
    if radius <= 0:
        return n
    good = np.isfinite(n[..., 0])
    filled = np.where(good[..., None], n, 0).astype(np.float32)
    k = 2 * radius + 1
    acc = cv2.boxFilter(filled, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    norm = np.linalg.norm(acc, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = acc / norm
    out[~good] = np.nan
    return out.astype(np.float32)


def ransac_planes(
    pts: np.ndarray, normals: np.ndarray, cfg: SegmenterConfig, rng: np.random.Generator
) -> tuple[list[Plane], np.ndarray]:
    """Remove large planes one after another; returns the planes and the per-point 'on a plane' flags."""
    total = len(pts)
    on_plane = np.zeros(total, bool)
    planes: list[Plane] = []
    cos_lim = np.cos(np.deg2rad(cfg.plane_normal_angle_deg))
    need = max(3, int(np.ceil(cfg.plane_min_share * total)))
    for _ in range(cfg.max_planes):
        idx = np.flatnonzero(~on_plane)
        if len(idx) < need:
            break
        sample = idx[rng.integers(0, len(idx), min(len(idx), cfg.ransac_sample_points))]
        sp, sn = pts[sample], normals[sample]
        tri = rng.integers(0, len(sample), (cfg.ransac_iterations, 3))
        a, b, c = sp[tri[:, 0]], sp[tri[:, 1]], sp[tri[:, 2]]
        hyp = np.cross(b - a, c - a)
        norm = np.linalg.norm(hyp, axis=1, keepdims=True)
        norm[norm < 1e-12] = np.inf
        hyp = hyp / norm
        off = -(hyp * a).sum(1)
        inl = np.abs(sp @ hyp.T + off) < cfg.plane_distance_m
        with np.errstate(invalid="ignore"):
            inl &= np.abs(sn @ hyp.T) > cos_lim
        best = int(np.argmax(inl.sum(0)))
        pn, po = hyp[best], float(off[best])
        if not np.isfinite(pn).all():
            break
        # least-squares refit on all inliers (twice: the first fit tightens the inlier set)
        free = ~on_plane
        for _refit in range(2):
            with np.errstate(invalid="ignore"):
                sel = free & (np.abs(pts @ pn + po) < cfg.plane_distance_m) & (np.abs(normals @ pn) > cos_lim)
            if sel.sum() < 3:
                break
            q = pts[sel]
            if len(q) > 20000:
                q = q[rng.integers(0, len(q), 20000)]
            mu = q.mean(0)
            _, _, vt = np.linalg.svd(q - mu, full_matrices=False)
            pn = vt[2]
            po = float(-pn @ mu)
        if po < 0:
            pn, po = -pn, -po
        with np.errstate(invalid="ignore"):
            sel = free & (np.abs(pts @ pn + po) < cfg.plane_distance_m) & (np.abs(normals @ pn) > cos_lim)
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


def _edge_tests(
    pts: np.ndarray, nrm: np.ndarray, inten: np.ndarray, a: tuple, b: tuple, cfg: SegmenterConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Connectability of block pairs a-b (slices); returns (connected, distance-ok)."""
    dp = pts[b] - pts[a]
    dist = np.linalg.norm(dp, axis=-1)
    c_d = dist < cfg.distance_threshold_m
    with np.errstate(invalid="ignore"):
        cos = (nrm[a] * nrm[b]).sum(-1)
        c_s = cos > np.cos(np.deg2rad(cfg.normal_angle_deg))
        c_c = np.abs(inten[b] - inten[a]) < cfg.intensity_threshold
        if cfg.method == "paper":
            return c_d & (c_s | c_c), c_d
        # refined: a convex crease (box top to side, the curve of a can) connects up to a larger angle;
        # colour alone connects only nearly aligned surfaces; a concave crease needs shape agreement.
        convex = (dp * (nrm[b] - nrm[a])).sum(-1) >= -cfg.convexity_tolerance * dist
        c_convex = convex & (cos > np.cos(np.deg2rad(cfg.convex_max_angle_deg)))
        c_colour = c_c & (cos > np.cos(np.deg2rad(cfg.colour_max_angle_deg)))
        conn = c_d & (c_s | c_convex | c_colour)
        if cfg.colour_cut_threshold > 0:
            conn &= np.abs(inten[b] - inten[a]) < cfg.colour_cut_threshold
        return conn, c_d


def _merge_fragments(
    lab: np.ndarray, sizes: np.ndarray, pairs: np.ndarray, min_size: float, passes: int = 3
) -> np.ndarray:
    """Merge clusters below `min_size` into the largest distance-connected neighbour; returns a label map."""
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


def segment_blocks(
    z: np.ndarray,
    valid: np.ndarray,
    gray: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    cfg: SegmenterConfig,
    rng: np.random.Generator,
    clock,
) -> BlockResult:
    """Cluster one frame; `z` in metres (0 invalid), `gray` float32 intensity 0-255."""
    timings: dict[str, float] = {}
    H, W = z.shape
    s = choose_block_px(z, fx, cfg)
    h, w = H // s, W // s
    if h < 3 or w < 3:
        raise ValueError(f"image: {W}x{H} is too small for {s}-pixel cells (need at least 3x3 cells)")
    vf = valid.astype(np.float32)
    share = _area_mean(vf, s, h, w)
    with np.errstate(invalid="ignore", divide="ignore"):
        zb = _area_mean(z, s, h, w) / share
        z2 = _area_mean(z * z, s, h, w) / share
        ib = _area_mean(gray * vf, s, h, w) / share
    std = np.sqrt(np.maximum(z2 - zb * zb, 0))
    ok = (share >= cfg.min_block_valid_share) & (std <= cfg.max_block_depth_std_m)
    ok &= (zb >= cfg.min_depth_m) & (zb <= cfg.max_depth_m)
    zb = np.where(ok, zb, 0).astype(np.float32)
    uc = (np.arange(w, dtype=np.float32) * s + (s - 1) / 2 - cx) / fx
    vc = (np.arange(h, dtype=np.float32) * s + (s - 1) / 2 - cy) / fy
    pts = np.stack([uc[None, :] * zb, vc[:, None] * zb, zb], axis=-1).astype(np.float32)
    timings["cells"] = clock.lap()

    if cfg.method == "paper":
        nrm = block_normals(pts, ok, cfg.distance_threshold_m, step=1)
    else:
        nrm = block_normals(pts, ok, cfg.distance_threshold_m, step=cfg.normal_step_blocks)
        nrm = smooth_normals(nrm, cfg.normal_smoothing_blocks)
    timings["normals"] = clock.lap()

    flat_ok = ok.ravel()
    idx_ok = np.flatnonzero(flat_ok)
    planes, on_plane = ransac_planes(pts.reshape(-1, 3)[idx_ok], nrm.reshape(-1, 3)[idx_ok], cfg, rng)
    active = np.zeros(h * w, bool)
    active[idx_ok[~on_plane]] = True
    active = active.reshape(h, w)
    timings["planes"] = clock.lap()

    ah, bh = (slice(None), slice(None, -1)), (slice(None), slice(1, None))
    av, bv = (slice(None, -1), slice(None)), (slice(1, None), slice(None))
    eh, dh = _edge_tests(pts, nrm, ib, ah, bh, cfg)
    ev, dv = _edge_tests(pts, nrm, ib, av, bv, cfg)
    eh &= active[ah] & active[bh]
    ev &= active[av] & active[bv]
    lab, n = _components(active, eh, ev)
    lab[~active] = 0
    sizes = np.bincount(lab.ravel(), weights=(share * (s * s)).ravel(), minlength=n)
    sizes[0] = 0
    num_raw = n - 1
    if cfg.merge_fragments and cfg.method != "paper":
        flat = np.arange(h * w).reshape(h, w)
        mh = dh & active[ah] & active[bh]
        mv = dv & active[av] & active[bv]
        pairs = np.concatenate(
            [
                np.stack([flat[ah][mh], flat[bh][mh]], 1),
                np.stack([flat[av][mv], flat[bv][mv]], 1),
            ]
        )
        lflat = lab.ravel()
        mapping = _merge_fragments(lab, sizes, lflat[pairs], cfg.min_cluster_points)
        lab = mapping[lab]
        sizes = np.bincount(lab.ravel(), weights=(share * (s * s)).ravel(), minlength=n)
        sizes[0] = 0
    timings["cluster"] = clock.lap()

    # size limits: pixel count and physical extent per cluster
    keep = (sizes >= cfg.min_cluster_points) & (sizes <= cfg.max_cluster_points)
    lf = lab.ravel()
    sel = lf > 0
    lo = np.full((n, 3), np.inf, np.float32)
    hi = np.full((n, 3), -np.inf, np.float32)
    p = pts.reshape(-1, 3)[sel]
    np.minimum.at(lo, lf[sel], p)
    np.maximum.at(hi, lf[sel], p)
    ext = (hi - lo).max(1) + s * lo[:, 2].clip(0) / fx  # a cell's own width counts
    keep &= (ext >= cfg.min_extent_m) & (ext <= cfg.max_extent_m)
    keep[0] = False
    cand = np.flatnonzero(keep)
    order = cand[np.argsort(-sizes[cand], kind="stable")]
    truncated = max(0, len(order) - cfg.max_proposals)
    order = order[: cfg.max_proposals]
    lut = np.zeros(n, np.uint16)
    lut[order] = np.arange(1, len(order) + 1, dtype=np.uint16)
    lb = lut[lab]
    num_dropped = int(np.count_nonzero(sizes[1:] > 0)) - len(order)
    timings["filter"] = clock.lap()

    labels = _pixel_labels(z, valid, lb, zb, s, planes, fx, fy, cx, cy, cfg)
    timings["pixels"] = clock.lap()
    return BlockResult(labels, s, planes, num_raw, max(num_dropped - truncated, 0), truncated, timings)


def _pixel_labels(
    z: np.ndarray,
    valid: np.ndarray,
    lb: np.ndarray,
    zb: np.ndarray,
    s: int,
    planes: list[Plane],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    cfg: SegmenterConfig,
) -> np.ndarray:
    """Back-project block clusters to pixels: every valid pixel joins the nearby block whose depth it matches."""
    H, W = z.shape
    h, w = lb.shape
    out = np.zeros((H, W), np.uint16)
    if not lb.any():
        return out
    tol = cfg.distance_threshold_m
    hh, ww = h * s, w * s
    lfull = cv2.resize(lb, (ww, hh), interpolation=cv2.INTER_NEAREST)
    zfull = cv2.resize(np.where(lb > 0, zb, 0).astype(np.float32), (ww, hh), interpolation=cv2.INTER_NEAREST)
    zc, vc = z[:hh, :ww], valid[:hh, :ww]
    own = (lfull > 0) & vc & (np.abs(zc - zfull) < tol)
    # pixels of blocks next to a cluster (mixed edge blocks, or a cluster's rim) look at the 3x3 blocks around
    near = cv2.dilate((lb > 0).astype(np.uint8), np.ones((3, 3), np.uint8))
    nearfull = cv2.resize(near, (ww, hh), interpolation=cv2.INTER_NEAREST).astype(bool)
    cand = nearfull & vc & ~own
    cv_, cu = np.nonzero(cand)
    if len(cv_):
        zz = zc[cv_, cu]
        bi, bj = cv_ // s, cu // s
        lpad = np.pad(lb, 1)
        zpad = np.pad(np.where(lb > 0, zb, np.inf).astype(np.float32), 1, constant_values=np.inf)
        best = np.full(len(cv_), tol, np.float32)
        lab = np.zeros(len(cv_), np.uint16)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                dz = np.abs(zz - zpad[bi + 1 + di, bj + 1 + dj])
                better = dz < best
                best = np.where(better, dz, best)
                lab = np.where(better, lpad[bi + 1 + di, bj + 1 + dj], lab)
        out[cv_, cu] = lab
    out[:hh, :ww][own] = lfull[own]
    if planes:
        # pixels on a removed plane stay background even inside an object's block (the object's base)
        pv, pu = np.nonzero(out)
        zz = z[pv, pu]
        q = np.stack([(pu - cx) / fx * zz, (pv - cy) / fy * zz, zz], 1)
        on = np.zeros(len(pv), bool)
        for pl in planes:
            on |= pl.distance(q) < cfg.plane_distance_m
        out[pv[on], pu[on]] = 0
    return out
