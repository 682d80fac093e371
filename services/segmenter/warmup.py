"""A synthetic tabletop the segmenter processes once at start-up, before any real frame.

The kernels' own warm-ups call each numba kernel on tiny inputs, but a real frame reaches specialisations they
do not (array layouts and types of the planes and proposal stages): on a fresh clone, whose numba cache is
empty, the first real frame spent 3.1 s compiling in the planes stage and 0.6 s in the proposals stage, past
the 1 s budget, so the first one or two frames of every new service timed out and their proposals were lost
(which frames depended on timing: a demo's pool differed between runs of the same seed). A whole frame with a
support plane, a tall object and a low flat one (the relief stage) goes through every stage a tabletop does.
"""

from __future__ import annotations

import numpy as np

from common.messages import CameraIntrinsics, Frame

HEIGHT, WIDTH = 270, 480
FOCAL_PX = 420.0
TABLE_DEPTH_M = 0.8  # along the optical axis at the image centre
TABLE_TILT = (0.6, 0.8)  # plane normal's (y, z) in the camera frame: the table seen from above at ~37 deg
OBJECTS = (  # (row, col, half-size px, height m, RGB): a box and a flat object within the relief stage's range
    (150, 170, 28, 0.06, (200, 40, 40)),
    (160, 320, 34, 0.008, (40, 60, 200)),
)
DEPTH_SCALE = 0.001


def warm_up_frame() -> Frame:
    """An RGB-D frame of a tilted table with two objects, deterministic, in the bridge's message type."""
    rng = np.random.default_rng(0)
    cy, cx = HEIGHT / 2, WIDTH / 2
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    ny, nz = TABLE_TILT
    d = TABLE_DEPTH_M * nz  # the plane n . X = d through (0, 0, TABLE_DEPTH_M)
    z = d / (ny * (v - cy) / FOCAL_PX + nz)
    color = np.clip(rng.normal(128, 6, (HEIGHT, WIDTH, 3)), 0, 255).astype(np.uint8)
    for r, c, s, h, rgb in OBJECTS:
        sl = np.s_[r - s : r + s, c - s : c + s]
        z[sl] -= h  # towards the camera, roughly along the table's normal at this tilt
        color[sl] = rgb
    z += rng.normal(0, 0.0005, z.shape)
    depth = np.round(z / DEPTH_SCALE).astype(np.uint16)
    return Frame(
        camera_id="warm-up",
        seq=0,
        intrinsics=CameraIntrinsics(width=WIDTH, height=HEIGHT, fx=FOCAL_PX, fy=FOCAL_PX, cx=cx, cy=cy),
        depth_scale=DEPTH_SCALE,
        color=color,
        depth=depth,
    )
