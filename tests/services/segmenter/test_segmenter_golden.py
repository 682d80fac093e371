"""Golden labels: the segmenter's pixel labels on the hand-made test scenes and two real RealSense frames (when
../shared/data is there), per method, as SHA-256 hashes.

They pin the behaviour through refactors of services/segmenter/ (issue 12 split conditional.py into stages
with these hashes unchanged). A mismatch means the labels changed: if that is intended (a better rule, new
defaults) or the libraries moved (OpenCV, numba, BLAS), print the new hashes with
`python tests/services/segmenter/test_segmenter_golden.py` and paste them here, saying why in the commit.
"""

from __future__ import annotations

import functools
import hashlib

import numpy as np
import pytest

from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals
from synth.testscenes import Scene, Shape, render, tabletop_scene, touching_boxes

W, H = 640, 360


@functools.cache
def scene(name: str):
    if name.startswith("real-"):  # a RealSense table top from ../shared/data (skipped where it is absent)
        from services.bridge.core import SourceError, open_source

        try:
            with open_source("shared:realsense-tabletop", start=int(name[5:]), max_frames=1) as src:
                return next(iter(src))
        except SourceError as e:
            pytest.skip(f"no real samples: {e}")
    if name == "mixed":
        return render(tabletop_scene(6, seed=1), width=W, height=H, noise_m=0.001, seed=2)[0]
    if name == "boxes":
        shapes = [
            Shape("box", (-0.2, -0.15, 0.04), (0.10, 0.08, 0.08), (200, 50, 50), yaw_deg=10),
            Shape("box", (0.15, -0.12, 0.06), (0.08, 0.08, 0.12), (50, 180, 60), yaw_deg=35),
            Shape("box", (-0.1, 0.18, 0.05), (0.12, 0.10, 0.10), (40, 60, 200), yaw_deg=60),
            Shape("box", (0.2, 0.15, 0.03), (0.09, 0.14, 0.06), (220, 200, 40), yaw_deg=80),
        ]
        return render(Scene(shapes=shapes), width=W, height=H, noise_m=0.001, seed=1)[0]
    if name == "touching-apart":
        return render(touching_boxes((200, 40, 40), (20, 20, 90), roll_deg=40), width=W, height=H, seed=3)[0]
    return render(touching_boxes((200, 40, 40), (200, 40, 40), roll_deg=0), width=W, height=H, seed=4)[0]


def labels_hash(name: str, method: str, compiled: bool) -> str:
    cfg = SegmenterConfig(method=method, compiled=compiled, time_budget_ms=1e6)  # no timeout under load
    pset = Segmenter(cfg).process(scene(name))
    assert pset.status == "ok", pset.error
    return hashlib.sha256(labels_from_proposals(pset).astype(np.uint16).tobytes()).hexdigest()[:16]


SCENES = ("mixed", "boxes", "touching-apart", "touching-alike", "real-0", "real-4")
# (scene, method): hash; the numba kernels and the numpy code give the same labels on these scenes
GOLDEN = {
    ("mixed", "refined"): "62c57ee66ebb1f1e",
    ("mixed", "paper"): "0a7fa9409adb6209",
    ("boxes", "refined"): "c9fb6fdb66730bd9",
    ("boxes", "paper"): "d84d454fcd44d49a",
    ("touching-apart", "refined"): "271852dae05a5926",
    ("touching-apart", "paper"): "6f44678e4df438ba",
    ("touching-alike", "refined"): "331cb667d9e72cb9",
    ("touching-alike", "paper"): "729afff1e5b5470b",
    ("real-0", "refined"): "78c9f8f63983994e",  # colour relief: the white bowls reach their rims
    ("real-0", "paper"): "2dfcd2f52b27a136",
    ("real-4", "refined"): "a956cbb4234679f5",
    ("real-4", "paper"): "519f90031c9af59b",
}


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "numpy"])
@pytest.mark.parametrize("key", list(GOLDEN), ids="-".join)
def test_labels_match_the_golden_hashes(key, compiled):
    name, method = key
    if compiled:
        from services.segmenter.jit import HAVE_NUMBA

        if not HAVE_NUMBA:
            pytest.skip("numba not installed")
    assert labels_hash(name, method, compiled) == GOLDEN[key]


if __name__ == "__main__":
    for name in SCENES:
        for method in ("refined", "paper"):
            hashes = {labels_hash(name, method, compiled) for compiled in (True, False)}
            note = "  # numba and numpy differ" if len(hashes) > 1 else ""
            print(f"    ({name!r}, {method!r}): {' / '.join(sorted(hashes))!r},{note}")
