"""Proposals from ground-truth instance masks (synthetic or annotated videos), for overlays, benchmarks and the
accuracy-vs-input-size measurement; crops are cut like the segmenter's (square window centred on the box,
mask applied, resized to `crop_size`)."""

from __future__ import annotations

import cv2
import numpy as np

from common.dataset import Intrinsics, VideoFrame
from common.masks import rle_encode
from common.messages import CameraIntrinsics, Proposal, ProposalSet

CROP_MARGIN = 0.1  # context around the box, share of its side (as the segmenter)
MIN_PIXELS = 100  # instances smaller than this are skipped (they are barely visible)
MAX_POINTS = 2000


def _square(img: np.ndarray, cy: float, cx: float, side: int) -> np.ndarray:
    h, w = img.shape[:2]
    y0, x0 = int(round(cy - side / 2)), int(round(cx - side / 2))
    out = np.zeros((side, side) + img.shape[2:], img.dtype)
    sy0, sx0, sy1, sx1 = max(y0, 0), max(x0, 0), min(y0 + side, h), min(x0 + side, w)
    if sy1 > sy0 and sx1 > sx0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def gt_proposal_set(
    frame: VideoFrame,
    intrinsics: Intrinsics,
    depth_scale: float = 0.001,
    crop_size: int = 224,
    camera_id: str = "gt",
    video: str = "",
    rng: np.random.Generator | None = None,
) -> tuple[ProposalSet, list[int]]:
    """One proposal per ground-truth instance; returns the set and each proposal's category id (0 if unknown)."""
    if frame.instance is None:
        raise ValueError(f"frame {frame.index}: no instance ground truth (instance/ folder) in this video")
    rng = rng or np.random.default_rng(frame.index)
    h, w = frame.depth.shape
    inst = frame.instance
    props: list[Proposal] = []
    cats: list[int] = []
    for iid in np.unique(inst):
        if iid == 0:
            continue
        m = inst == iid
        n = int(m.sum())
        if n < MIN_PIXELS:
            continue
        rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
        box = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
        side = max(int(round(max(box[2] - box[0], box[3] - box[1]) * (1 + 2 * CROP_MARGIN))), 2)
        cy, cx = (box[1] + box[3]) / 2, (box[0] + box[2]) / 2
        mw = _square(m.astype(np.uint8), cy, cx, side)
        rgb = _square(frame.color, cy, cx, side) * mw[..., None]
        dep = _square(frame.depth, cy, cx, side) * mw
        interp = cv2.INTER_AREA if side > crop_size else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (crop_size, crop_size), interpolation=interp)
        dep = cv2.resize(dep, (crop_size, crop_size), interpolation=cv2.INTER_NEAREST)
        v, u = np.nonzero(m & (frame.depth > 0))
        z = frame.depth[v, u].astype(np.float32) * depth_scale
        pts = np.stack(
            [(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], 1
        )
        pts = pts.astype(np.float32)
        if len(pts) > MAX_POINTS:
            pts = pts[rng.choice(len(pts), MAX_POINTS, replace=False)]
        cat = 0
        if frame.category is not None:
            vals = frame.category[m]
            cat = int(np.bincount(vals).argmax()) if vals.size else 0
        idx = len(props)
        props.append(
            Proposal(
                proposal_id=f"{camera_id}/{video}/{frame.index}/{idx}",
                index=idx,
                box=box,
                mask=rle_encode(m),
                centroid=tuple(float(c) for c in (pts.mean(0) if len(pts) else np.zeros(3))),
                extent=tuple(float(c) for c in (np.ptp(pts, 0) if len(pts) else np.zeros(3))),
                num_points=int(len(v)),
                rgb_crop=np.ascontiguousarray(rgb, np.uint8),
                depth_crop=np.ascontiguousarray(dep, np.uint16),
                points=pts if len(pts) else None,
            )
        )
        cats.append(cat)
    pset = ProposalSet(
        camera_id=camera_id,
        seq=frame.index,
        video=video,
        frame_index=frame.index,
        image_size=(h, w),
        intrinsics=CameraIntrinsics(**intrinsics.to_dict()),
        pose=frame.pose.tolist() if frame.pose is not None else None,
        depth_scale=depth_scale,
        method="ground-truth",
        proposals=props,
    )
    return pset, cats
