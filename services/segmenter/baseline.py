"""The comparison baseline (`--method dbscan`): Open3D plane removal + `cluster_dbscan` on a voxel grid.

Distance only (no normals or colour in the clustering), as a typical Open3D pipeline would do it: voxelise
the valid pixels (`dbscan_voxel_m`; no normals: the baseline does not use them), remove planes with
`segment_plane` (fitted on an even sample of the points) while one holds `plane_min_share` of them, run `cluster_dbscan(eps=sigma_d)` on the
rest, and give every pixel its voxel's cluster (nearest-voxel masks). The pixel label image then goes
through the same proposal builder as the conditional method, so outputs are identical in form.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from common.messages import CameraIntrinsics

if TYPE_CHECKING:
    from services.segmenter.core import Clock, SegmenterConfig


def segment_dbscan(
    z: np.ndarray, valid: np.ndarray, intr: CameraIntrinsics, cfg: SegmenterConfig, clock: Clock
) -> tuple[np.ndarray, dict]:
    import open3d as o3d

    timings: dict[str, float] = {}
    H, W = z.shape
    vv, uu = np.nonzero(valid & (z >= cfg.min_depth_m) & (z <= cfg.max_depth_m))
    zz = z[vv, uu]
    pts = np.stack([(uu - intr.cx) / intr.fx * zz, (vv - intr.cy) / intr.fy * zz, zz], 1).astype(np.float32)
    keys = np.floor(pts * np.float32(1.0 / cfg.dbscan_voxel_m)).astype(np.int64)
    keys -= keys.min(0) if len(keys) else 0
    span = keys.max(0) + 1 if len(keys) else np.ones(3, np.int64)
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    nvox = len(counts)
    vox = np.stack([np.bincount(inverse, weights=pts[:, i], minlength=nvox) for i in range(3)], 1)
    vox /= counts[:, None]  # float64 voxel centroids for Open3D
    timings["voxels"] = clock.lap()

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(vox))
    timings["cloud"] = clock.lap()

    # planes are fitted on an even sample of the points (voxels would over-weight far surfaces, which hold
    # many voxels for few pixels); voxels within the inlier distance of a plane go with it
    keep = np.ones(nvox, bool)
    step = max(1, len(pts) // cfg.dbscan_plane_sample)
    sample = pts[::step].astype(np.float64)
    alive = np.ones(len(sample), bool)
    planes = 0
    for _ in range(cfg.max_planes):
        idx = np.flatnonzero(alive)
        if len(idx) < max(3, cfg.plane_min_share * len(sample)):
            break
        sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample[idx]))
        model, inl = sub.segment_plane(
            distance_threshold=cfg.plane_distance_m, ransac_n=3, num_iterations=cfg.ransac_iterations * 5
        )
        if len(inl) < cfg.plane_min_share * len(sample):
            break
        n, d = np.asarray(model[:3]), float(model[3])
        alive[idx[np.asarray(inl, dtype=np.int64)]] = False
        keep &= np.abs(vox @ n + d) >= cfg.plane_distance_m
        planes += 1
    timings["planes"] = clock.lap()

    idx = np.flatnonzero(keep)
    vlab = np.full(nvox, -1, np.int64)
    if len(idx):
        rest = pcd.select_by_index(idx.tolist())
        lab = np.asarray(rest.cluster_dbscan(eps=cfg.distance_threshold_m, min_points=cfg.dbscan_min_points))
        vlab[idx] = lab
    timings["cluster"] = clock.lap()

    # size limits on voxel clusters (pixel counts and extent), largest first
    n = int(vlab.max()) + 1
    out = np.zeros((H, W), np.uint16)
    truncated = 0
    if n > 0:
        plab = vlab[inverse]
        on = plab >= 0
        sizes = np.bincount(plab[on], minlength=n)
        ext = np.zeros(n)
        lv = np.flatnonzero(vlab >= 0)  # DBSCAN noise (-1) belongs to no cluster
        for i in range(3):
            lo = np.full(n, np.inf)
            hi = np.full(n, -np.inf)
            np.minimum.at(lo, vlab[lv], vox[lv, i])
            np.maximum.at(hi, vlab[lv], vox[lv, i])
            ext = np.maximum(ext, np.where(np.isfinite(hi - lo), hi - lo, 0))
        ok = (sizes >= cfg.min_cluster_points) & (sizes <= cfg.max_cluster_points)
        ok &= (ext + cfg.dbscan_voxel_m >= cfg.min_extent_m) & (ext <= cfg.max_extent_m)
        cand = np.flatnonzero(ok)
        order = cand[np.argsort(-sizes[cand], kind="stable")]
        truncated = max(0, len(order) - cfg.max_proposals)
        order = order[: cfg.max_proposals]
        lut = np.zeros(n + 1, np.uint16)
        lut[order + 1] = np.arange(1, len(order) + 1, dtype=np.uint16)
        out[vv, uu] = lut[plab + 1]
    timings["pixels"] = clock.lap()
    return out, {"timings_ms": timings, "planes": planes, "truncated": truncated}
