"""Segmentation on the real samples in ../shared/data, which have no per-instance ground truth.

- ``d435`` (ClearGrasp D435, 1280x720 scaled to 540x960): the scene with opaque replicas (good depth) and the
  same scene with the transparent objects (raw depth, holes). Ground truth: the connected components of the
  one transparent-object mask (the replicas stand in the same places), so touching objects count as one and
  the other things on the table (not in the mask) are unscored false positives: a figure to compare
  methods and versions, not an absolute score.
- ``realsense`` (UOIS examples, 480x640): no ground truth at all; `compare_to` scores a run against the
  labels of an earlier run saved with `save_labels` (agreement with today's segmenter, not accuracy).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from common.messages import CameraIntrinsics, Frame
from common.metrics import SegmentationAccumulator
from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals

SHARED_DATA = Path(
    os.environ.get("WEAKSIGHT_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")
)
D435_SCALE = 0.75  # 1280x720 -> 960x540, the paper's QHD


def _frame(color_bgr: np.ndarray, depth: np.ndarray, k: tuple, name: str, seq: int) -> Frame:
    h, w = depth.shape
    fx, fy, cx, cy = k
    return Frame(
        camera_id="real", seq=seq, intrinsics=CameraIntrinsics(width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy),
        color=np.ascontiguousarray(color_bgr[..., ::-1]), depth=depth.astype(np.uint16), video=name, source=name,
    )  # fmt: skip


def real_samples(root: Path = SHARED_DATA) -> Iterator[tuple[str, Frame, np.ndarray | None]]:
    """(set name, frame, instance ground truth or None) of every shared real frame; absent folders skipped."""
    d4 = root / "d435-transparent"
    for i, mpath in enumerate(sorted(d4.glob("*-transparent-mask.png")) if d4.is_dir() else []):
        mask = cv2.imread(str(mpath), cv2.IMREAD_GRAYSCALE)
        for variant in ("opaque", "transparent"):
            stem = str(mpath).replace("-transparent-mask.png", f"-{variant}")
            color, depth = cv2.imread(stem + "-rgb.jpg"), cv2.imread(stem + "-depth-mm.png", cv2.IMREAD_UNCHANGED)
            if color is None or depth is None or mask is None:
                continue
            size = (int(round(color.shape[1] * D435_SCALE)), int(round(color.shape[0] * D435_SCALE)))
            color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            gt = cv2.connectedComponents(
                (cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST) > 0).astype(np.uint8)
            )[1]
            k = (921 * D435_SCALE, 921 * D435_SCALE, 642 * D435_SCALE, 359 * D435_SCALE)
            yield f"d435-{variant}", _frame(color, depth, k, f"d435-{variant}", i), gt
    rs = root / "realsense-tabletop"
    if (rs / "camera_params.json").exists():
        p = json.loads((rs / "camera_params.json").read_text())
        for i, cpath in enumerate(sorted(rs.glob("*-color.png"))):
            color = cv2.imread(str(cpath))
            depth = cv2.imread(str(cpath).replace("-color.png", "-depth.png"), cv2.IMREAD_UNCHANGED)
            if color is not None and depth is not None:
                k = (p["fx"], p["fy"], p["x_offset"], p["y_offset"])
                yield "realsense", _frame(color, depth, k, "realsense", i), None


def evaluate_real(
    config: SegmenterConfig | None = None, root: Path = SHARED_DATA, reference: dict | None = None
) -> tuple[dict, dict[str, np.ndarray]]:
    """Scores per real set (against the mask components, or against `reference` labels where a set has no
    ground truth), and every frame's predicted labels keyed 'set/index' (for `save_labels`)."""
    seg = Segmenter(config or SegmenterConfig())
    accs: dict[str, SegmentationAccumulator] = {}
    labels: dict[str, np.ndarray] = {}
    counts: dict[str, list[int]] = {}
    for name, frame, gt in real_samples(root):
        pset = seg.process(frame)
        pred = labels_from_proposals(pset)
        key = f"{name}/{frame.seq}"
        labels[key] = pred
        counts.setdefault(name, []).append(len(pset.proposals))
        ref = gt if gt is not None else (reference or {}).get(key)
        if ref is not None:
            accs.setdefault(name, SegmentationAccumulator()).add(ref.astype(np.int32), pred)
    out = {
        name: {
            "frames": len(c),
            "proposals_mean": float(np.mean(c)),
            "scored_against": "mask components" if name.startswith("d435") else "reference labels",
            **({"scores": accs[name].summary()} if name in accs else {}),
        }
        for name, c in counts.items()
    }
    return out, labels


def save_labels(path: Path, labels: dict[str, np.ndarray]) -> None:
    np.savez_compressed(path, **{k.replace("/", "__"): v.astype(np.uint16) for k, v in labels.items()})


def load_labels(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k.replace("__", "/"): z[k].astype(np.int32) for k in z.files}
