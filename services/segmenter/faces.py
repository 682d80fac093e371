"""Faces under boards (refined): what stands on a shelf's board, flush with the shelf's front face below it.

RANSAC's planes are infinite: a can at a board's front edge, its front in the plane of the face under the
board, was a third that face's inliers and the rest that face's remnant (grow.remnant_filter). `release_over`
gives such cells back after the plane stage.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.planes import Plane

_K3 = np.ones((3, 3), np.uint8)
EDGE_GAP_CELLS = (
    3  # two planes meeting at an edge: their inliers this close on the grid (mixed cells between)
)


def release_over(
    pts: np.ndarray,
    on_plane: np.ndarray,
    plane_id: np.ndarray,
    planes: list[Plane],
    flat_idx: np.ndarray,
    grid_shape: tuple[int, int],
    cfg: SegmenterConfig,
) -> np.ndarray:
    """RANSAC's planes are infinite: a can standing at a shelf board's front edge, its front flush with the
    shelf's front face below the board, is that face's inliers. A plane that meets another plane facing up (a
    board, a floor: its normal within `over_up_deg` of the image's up, -y), not parallel, along an edge (at
    least `over_edge_cells` of its cells within EDGE_GAP_CELLS of that plane's, at most `over_edge_drop_m`
    under it: a board's thickness) and lies mostly
    under it gives back its inliers more than `over_release_m` above that plane (`on_plane`, `plane_id`
    changed in place) and records it in `under`, for the remnant filter. A bin's walls stand above its floor and
    keep theirs; a board lies behind the face in front of it, but the face does not face up; the room's walls
    seen past a table meet the floor, not the table. Returns the (N,) flags of the cells given back."""
    released = np.zeros(len(pts), bool)
    if cfg.over_release_m <= 0 or len(planes) < 2:
        return released
    nrm = np.array([p.normal for p in planes], np.float32)
    off = np.array([p.offset for p in planes], np.float32)
    cos_par = np.cos(np.deg2rad(cfg.support_parallel_deg))
    up = -nrm[:, 1] >= np.cos(np.deg2rad(cfg.over_up_deg))  # (camera frame: y points down the image)
    lim = np.float32(cfg.over_release_m)
    grid = np.full(grid_shape[0] * grid_shape[1], -1, np.int32)
    grid[flat_idx] = plane_id
    grid = grid.reshape(grid_shape)
    for j, pl in enumerate(planes):
        rows = np.flatnonzero(plane_id == j)
        under = []
        for k in np.flatnonzero(up):
            if k == j or abs(float(nrm[j] @ nrm[k])) > cos_par:
                continue
            hk = pts[rows] @ nrm[k] + off[k]
            if np.count_nonzero(hk < lim) < cfg.over_under_share * len(rows):
                continue
            near = cv2.dilate((grid == k).astype(np.uint8), _K3, iterations=EDGE_GAP_CELLS)
            beside = near.ravel()[flat_idx[rows]] > 0
            if np.count_nonzero(beside & (hk > -cfg.over_edge_drop_m)) < cfg.over_edge_cells:
                continue
            under.append(int(k))
            free = rows[hk > lim]
            on_plane[free], plane_id[free], released[free] = False, -1, True
            rows = rows[hk <= lim]
        pl.under = tuple(under)
    return released
