"""Offline pictures of the whole pipeline: segmenter (or ground-truth masks) + recognizer over a recorded
video folder, one overlay PNG per frame (`weaksight eval overlay`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import cv2

from common.dataset import VideoReader
from common.gtprops import gt_proposal_set
from common.messages import CameraIntrinsics, Frame
from services.recognizer.overlay import draw_overlay
from services.segmenter.core import Segmenter


def overlay_video(
    video_dir: str | Path,
    out_dir: str | Path,
    recognizer: Any,
    proposals: Literal["segmenter", "gt"] = "segmenter",
    max_frames: int | None = None,
    stride: int = 1,
    progress: Any = None,
) -> list[Path]:
    """Recognize every `stride`-th frame of a video folder and write overlay PNGs; returns their paths."""
    reader = VideoReader(video_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    intr = reader.intrinsics
    ds = reader.manifest.depth_scale
    segmenter = None
    if proposals == "segmenter":
        segmenter = Segmenter()
    elif proposals != "gt":
        raise ValueError(f"proposals: expected 'segmenter' or 'gt', got {proposals!r}")

    indices = list(range(0, len(reader), max(1, stride)))[: max_frames or None]
    written: list[Path] = []
    for i in indices:
        vf = reader[i]
        if segmenter is not None:
            frame = Frame(
                camera_id=reader.manifest.camera_id,
                seq=i,
                intrinsics=CameraIntrinsics(**intr.to_dict()),
                depth_scale=ds,
                pose=vf.pose.tolist() if vf.pose is not None else None,
                color=vf.color,
                depth=vf.depth,
                video=reader.root.name,
                frame_index=i,
            )
            pset = segmenter.process(frame)
        else:
            pset, _ = gt_proposal_set(
                vf, intr, ds, camera_id=reader.manifest.camera_id, video=reader.root.name
            )
        result = recognizer.recognize(pset)
        path = out / f"{i:06d}.png"
        cv2.imwrite(str(path), draw_overlay(vf.color, result))
        written.append(path)
        if progress is not None:
            progress()
    return written
