"""Plane removal (planes.py): a plane under a board gives back what stands on the board in its plane."""

from __future__ import annotations

import numpy as np
import pytest
from test_segmenter_appearance import synth_test_frame  # the same folder: on sys.path, as pytest imports it

from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals
from services.segmenter.jit import HAVE_NUMBA


def _best_iou(pred: np.ndarray, obj: np.ndarray) -> float:
    ids = np.unique(pred[obj])
    return max(
        (np.count_nonzero((pred == i) & obj) / np.count_nonzero((pred == i) | obj) for i in ids if i),
        default=0.0,
    )


def test_a_can_flush_with_the_shelf_front_is_one_proposal():
    # world seed 29, test video 3: a can at the board's front edge, its front in the plane of the shelf's front
    # face below the board. RANSAC took a third of it as that face; the rest was dropped as the face's remnant
    frame, instance = synth_test_frame(29, 3, "shelf")
    can = instance == 5
    ious = {}
    for release in (0.02, 0.0):
        ps = Segmenter(SegmenterConfig(time_budget_ms=30000, over_release_m=release)).process(frame)
        assert ps.status == "ok", ps.error
        ious[release] = _best_iou(labels_from_proposals(ps), can)
    assert ious[0.02] > 0.75 and ious[0.0] < 0.1, ious


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")
def test_sides_kernel_matches_numpy():
    """A point set's length and width along its covariance axes: the moment kernels give numpy's (a 40 x 10 cm
    board in any pose, with noise), and an empty selection is (0, 0)."""
    from services.segmenter.sides import _sides

    rng = np.random.default_rng(2)
    for _ in range(30):
        uv = rng.random((3000, 2)) * [0.4, 0.1]
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        pts = (np.c_[uv, rng.normal(0, 0.002, 3000)] @ rot.T + [0, 0, 1]).astype(np.float32)
        sel = rng.random(3000) < rng.random()
        a, b = _sides(pts, sel, True), _sides(pts, sel, False)
        assert np.allclose(a, b, atol=1e-6)
        if sel.sum() > 500:
            assert 0.38 < a[0] < 0.41 and 0.08 < a[1] < 0.11
    assert _sides(pts, np.zeros(3000, bool), True) == (0.0, 0.0)
