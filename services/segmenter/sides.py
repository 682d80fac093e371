"""A point set's length along its main axis and width along the second (a support candidate's sides,
planes._bounding): float64 moments in one pass, the covariance's axes, the projections' span."""

from __future__ import annotations

import numpy as np

from services.segmenter.jit import HAVE_NUMBA, njit


def _sides(pts: np.ndarray, sel: np.ndarray, compiled: bool = True) -> tuple[float, float]:
    """Length of the selected points along their main axis and their width along the second one (the
    covariance's axes, in float64)."""
    if compiled and HAVE_NUMBA:
        mom = _moments_kernel(pts, sel, np.zeros(10))
        if mom[0] == 0:
            return 0.0, 0.0
        mu = mom[1:4] / mom[0]
        cov = (
            np.array([[mom[4], mom[5], mom[6]], [mom[5], mom[7], mom[8]], [mom[6], mom[8], mom[9]]]) / mom[0]
        )
        cov -= np.outer(mu, mu)
        axes = np.ascontiguousarray(np.linalg.eigh(cov)[1][:, ::-1][:, :2].T)
        lo, hi = _span_kernel(pts, sel, axes, np.full(2, np.inf), np.full(2, -np.inf))
        side = hi - lo
        return float(side[0]), float(side[1])
    q = pts[sel].astype(np.float64)
    if len(q) == 0:
        return 0.0, 0.0
    mu = q.mean(0)
    cov = (q.T @ q) / len(q) - np.outer(mu, mu)
    proj = q @ np.linalg.eigh(cov)[1][:, ::-1][:, :2]
    side = proj.max(0) - proj.min(0)
    return float(side[0]), float(side[1])


@njit
def _moments_kernel(pts, sel, mom):
    """`_sides`' count, sums and second moments (float64) of the selected rows."""
    for i in range(pts.shape[0]):
        if sel[i]:
            x, y, z = np.float64(pts[i, 0]), np.float64(pts[i, 1]), np.float64(pts[i, 2])
            mom[0] += 1
            mom[1] += x
            mom[2] += y
            mom[3] += z
            mom[4] += x * x
            mom[5] += x * y
            mom[6] += x * z
            mom[7] += y * y
            mom[8] += y * z
            mom[9] += z * z
    return mom


@njit
def _span_kernel(pts, sel, axes, lo, hi):
    """`_sides`' projections' minimum and maximum on the two axes."""
    for i in range(pts.shape[0]):
        if sel[i]:
            for a in range(2):
                v = (
                    np.float64(pts[i, 0]) * axes[a, 0]
                    + np.float64(pts[i, 1]) * axes[a, 1]
                    + np.float64(pts[i, 2]) * axes[a, 2]
                )
                lo[a] = min(lo[a], v)
                hi[a] = max(hi[a], v)
    return lo, hi


def warm_up() -> None:
    """Compile (or load from numba's cache) the moment kernels on a tiny input."""
    if not HAVE_NUMBA:
        return
    pts, sel = np.ones((4, 3), np.float32), np.ones(4, bool)
    _moments_kernel(pts, sel, np.zeros(10))
    _span_kernel(pts, sel, np.eye(3)[:2].copy(), np.zeros(2), np.zeros(2))
