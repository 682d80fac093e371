"""Low relief (refined): objects flatter than the plane stage's inlier distance, taken back from the planes.

A chain lying on a table (wire 6-14 mm thick), a flat cloth or a glove's fingers rise less than
`plane_distance_m` (1 cm) above the table, so RANSAC counts their cells as table and they vanish, or only
their highest bits (a chain's upright links) survive as fragments below the size limits. A cell's mean
depth averages its pixels, so the table's own cells scatter far less than that around the plane: a removed
cell that rises more than `relief_sigmas` times that scatter (a robust sigma of the plane's own cells, at
least `relief_min_m`) is not table. Such cells come back when they form a group of at least
`relief_min_cells` cells (single cells are noise, flying pixels at an object's base) and no cell of the group
touches a cell higher than `relief_tall_m` (a group at the foot of a tall object is that object's low part, or
cells mixing it with the table; apart it would be a fragment); their pixels then
skip the pixel stage's per-pixel plane test, which a pixel's noise (2-9 mm on a time-of-flight sensor at a
grazing angle) cannot pass or fail at these heights.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.planes import Plane

_K3 = np.ones((3, 3), np.uint8)
MAD_TO_SIGMA = 1.4826  # a normal distribution's sigma over its median absolute deviation
MIN_PLANE_CELLS = 50  # fewer of a plane's cells give no usable scatter


def relief_cells(
    p_ok: np.ndarray,
    idx_ok: np.ndarray,
    on_plane: np.ndarray,
    planes: list[Plane],
    grid_shape: tuple[int, int],
    cfg: SegmenterConfig,
) -> np.ndarray:
    """(h, w) bool: removed cells that rise clearly above their plane, in groups (see the module doc).

    `p_ok` (N, 3) are the usable cells' centres at flat grid indices `idx_ok`; `on_plane` (N,) the cells
    the plane stage removed."""
    h, w = grid_shape
    out = np.zeros(h * w, bool)
    if cfg.relief_sigmas <= 0 or not planes or not on_plane.any():
        return out.reshape(h, w)
    q = p_ok[on_plane]
    gi = idx_ok[on_plane]
    # signed height over every removed plane (normals face the camera: objects are on the + side); a cell
    # belongs to the plane it lies closest to
    d = np.stack([q @ p.normal.astype(np.float32) + np.float32(p.offset) for p in planes], 1)
    k = np.argmin(np.abs(d), 1)
    dk = d[np.arange(len(q)), k]
    # depth noise grows with the square of the distance (time of flight and stereo alike): heights are
    # compared in units of the scatter at the plane's median depth, scaled by (z / that depth)^2
    zq = np.maximum(q[:, 2], np.float32(1e-3))
    cand = np.zeros(len(q), bool)
    foot = np.zeros(len(q), bool)
    rest = p_ok[~on_plane]
    for j in range(len(planes)):
        sel = k == j
        if np.count_nonzero(sel) < MIN_PLANE_CELLS:
            continue
        # no cell at the foot of a tall object: a cell straddling its outline mixes table and object
        # depths into a mean just above the table, and a ring of them would bridge it to its neighbours
        pl = planes[j]
        tall = np.zeros(h * w, np.uint8)
        tall[
            idx_ok[~on_plane][rest @ pl.normal.astype(np.float32) + np.float32(pl.offset) > cfg.relief_tall_m]
        ] = 1
        foot[sel] = cv2.dilate(tall.reshape(h, w), _K3).ravel()[gi[sel]] > 0
        zz = zq[sel]
        zz = (zz / np.median(zz)) ** 2
        rj = dk[sel] / zz
        med = float(np.median(rj))
        sigma = MAD_TO_SIGMA * float(np.median(np.abs(rj - med)))
        lim = med + max(cfg.relief_sigmas * sigma, cfg.relief_min_m)
        if lim >= cfg.plane_distance_m:  # a plane this noisy hides nothing the inlier distance does not
            continue
        cand[sel] = (rj > lim) & (dk[sel] > med + cfg.relief_min_m)
    if not cand.any():
        return out.reshape(h, w)
    img = np.zeros(h * w, np.uint8)
    img[gi[cand]] = 1
    n, lab, stats, _ = cv2.connectedComponentsWithStats(img.reshape(h, w), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= cfg.relief_min_cells
    keep[0] = False
    # a group that reaches the foot of a tall object is that object's low part (a pipe joint's flange, a
    # glove's fingers), not an object of its own: as a separate proposal it would be a fragment the GP
    # mislabels, so the whole group stays with the table, as without this stage
    keep[np.unique(lab.ravel()[gi[cand & foot]])] = False
    return keep[lab]
