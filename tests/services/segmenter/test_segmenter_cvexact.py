"""The numba twins of cv2.resize (services/segmenter/cvexact.py) give OpenCV's bytes: the crops of the compiled
proposal path equal the numpy/cv2 path's on random images and masks (shrinking by non-integer and integer
factors, enlarging, windows leaving the image), and the cell sums equal cv2's INTER_AREA means."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.segmenter.core import SegmenterConfig
from services.segmenter.cvexact import FAST_AREA_MIN, area_table, cell_sums, nn_offsets
from services.segmenter.jit import HAVE_NUMBA
from services.segmenter.proposals import _crops

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


@pytest.mark.parametrize("crop_size", [224, 61, 16])
def test_compiled_crops_match_cv2(crop_size: int) -> None:
    rng = np.random.default_rng(crop_size)
    H, W = 300, 420
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.integers(0, 5000, (H, W), dtype=np.uint16)
    sizes = [(2, 2), (crop_size // 2, crop_size), (crop_size, crop_size), (2 * crop_size, crop_size)]
    sizes += [tuple(int(v) for v in rng.integers(3, 290, 2)) for _ in range(30)]
    for t, (bh, bw) in enumerate(sizes):
        bh, bw = min(bh, H), min(bw, W)
        y0, x0 = int(rng.integers(0, H - bh + 1)), int(rng.integers(0, W - bw + 1))
        if t % 5 == 0:  # at the image's edge: the window leaves the image
            y0, x0 = (0, W - bw) if t % 2 else (H - bh, 0)
        m = rng.random((bh, bw)) < rng.uniform(0.2, 1.0)
        m[0, :] = m[-1, :] = m[:, 0] = m[:, -1] = True  # a tight box
        box = (x0, y0, x0 + bw, y0 + bh)
        for margin in (0.0, 0.1, 0.5):
            cfg = SegmenterConfig(crop_size=crop_size, crop_margin=margin)
            a_rgb, a_dep = _crops(color, depth, m, box, cfg, compiled=False)
            b_rgb, b_dep = _crops(color, depth, m, box, cfg, compiled=True)
            assert a_rgb.dtype == b_rgb.dtype and a_dep.dtype == b_dep.dtype
            assert np.array_equal(a_rgb, b_rgb), (box, margin)
            assert np.array_equal(a_dep, b_dep), (box, margin)


def test_tables_follow_cv2_paths() -> None:
    assert area_table(448, 224) is None  # an integer factor: OpenCV's fast area path, cv2 runs it
    assert area_table(200, 224) is None  # not a shrink
    di, si, al, start = area_table(300, 224)
    assert di[0] == 0 and di[-1] == 223 and si[-1] == 299 and al.dtype == np.float32
    assert np.allclose(np.bincount(di, weights=al), 1.0, atol=1e-5)  # every output is a weighted mean
    assert start[0] == 0 and start[-1] == len(di) and np.all(di[start[:-1]] == np.arange(224))
    assert nn_offsets(300, 224)[-1] <= 299


@pytest.mark.parametrize("s", list(range(FAST_AREA_MIN, 13)))
def test_cell_sums_match_cv2(s: int) -> None:
    rng = np.random.default_rng(s)
    h, w = 9, 13
    H, W = h * s + int(rng.integers(0, s)), w * s + int(rng.integers(0, s))
    z = (0.3 + 2 * rng.random((H, W))).astype(np.float32)
    z[rng.random((H, W)) < 0.4] = 0
    col = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    share, rgb, zs, z2s, uz, vz = cell_sums(z, col, s, h, w, True)

    def area(img: np.ndarray) -> np.ndarray:
        return cv2.resize(img[: h * s, : w * s], (w, h), interpolation=cv2.INTER_AREA)

    u = np.arange(W, dtype=np.float32)[None, :]
    v = np.arange(H, dtype=np.float32)[:, None]
    want = (area((z > 0).astype(np.float32)), area(col), area(z), area(z * z), area(z * u), area(z * v))
    for name, a, b in zip(
        ("share", "rgb", "zs", "z2s", "uz", "vz"), want, (share, rgb, zs, z2s, uz, vz), strict=True
    ):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name


@pytest.mark.parametrize("s", [2, 3, 5, 7, 10, 12])
def test_fill_empty_reads_the_nearest_resize(s: int) -> None:
    from services.segmenter.pixels import fill_empty

    rng = np.random.default_rng(s)
    h, w = 11, 17
    cells = rng.integers(0, 4, (h, w)).astype(np.uint16)
    out = rng.integers(0, 3, (h * s + 3, w * s + 2)).astype(np.uint16)
    valid = rng.random((h * s, w * s)) < 0.3
    up = cv2.resize(cells, (w * s, h * s), interpolation=cv2.INTER_NEAREST)
    want = out.copy()
    m = (want[: h * s, : w * s] == 0) & ~valid & (up > 0)
    want[: h * s, : w * s][m] = up[m]
    got = out.copy()
    assert fill_empty(got, cells, valid, (w * s, h * s)) == int(m.sum())
    assert np.array_equal(got, want)
    got = out.copy()
    assert fill_empty(got, up, valid) == int(m.sum())
    assert np.array_equal(got, want)
