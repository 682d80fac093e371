"""Overlay pictures and ground-truth proposals."""

from __future__ import annotations

import numpy as np
import pytest

from common.dataset import Intrinsics, VideoFrame
from common.gtprops import gt_proposal_set
from common.messages import ProposalResult, SemanticResult
from services.recognizer.overlay import ALPHA, PALETTE, draw_overlay


def _result(label_map: np.ndarray) -> SemanticResult:
    return SemanticResult(
        camera_id="cam0",
        seq=3,
        model_version="default-untrained",
        model_is_default=True,
        classes=["a", "b", "c"],
        results=[
            ProposalResult(
                proposal_id="p0",
                index=0,
                class_index=1,
                class_name="b",
                probability=0.9,
                box=(10, 20, 40, 50),
            ),
            ProposalResult(
                proposal_id="p1", index=1, usable=False, reason="empty mask", box=(60, 60, 70, 70)
            ),
        ],
        label_map=label_map,
    )


def test_draw_overlay_blends_class_colour_and_writes_text() -> None:
    color = np.full((100, 120, 3), 200, np.uint8)
    lm = np.zeros((100, 120), np.uint8)
    lm[25:45, 15:35] = 2  # class index 1 -> "b"
    out = draw_overlay(color, _result(lm))
    assert out.shape == color.shape and out.dtype == np.uint8
    expect_rgb = (1 - ALPHA) * 200 + ALPHA * PALETTE[1].astype(float)
    assert np.allclose(out[35, 25][::-1], expect_rgb, atol=1.5)  # BGR out
    assert np.array_equal(out[90, 100], [200, 200, 200])  # background untouched
    assert (out[:12, :60] != 200).any()  # the header text
    with pytest.raises(ValueError, match="label_map"):
        draw_overlay(color, _result(np.zeros((10, 10), np.uint8)))
    with pytest.raises(ValueError, match="color"):
        draw_overlay(color[..., 0], _result(lm))


def test_gt_proposals_from_instance_masks() -> None:
    h, w = 60, 80
    inst = np.zeros((h, w), np.uint16)
    inst[10:30, 10:30] = 1
    inst[35:55, 40:70] = 2
    inst[0:3, 0:3] = 3  # too small: skipped
    cat = np.zeros((h, w), np.uint8)
    cat[inst == 1] = 4
    cat[inst == 2] = 7
    depth = np.where(inst > 0, 800, 0).astype(np.uint16)
    color = np.full((h, w, 3), 90, np.uint8)
    vf = VideoFrame(index=5, color=color, depth=depth, instance=inst, category=cat)
    intr = Intrinsics(width=w, height=h, fx=60.0, fy=60.0, cx=40.0, cy=30.0)
    pset, cats = gt_proposal_set(vf, intr, crop_size=32)
    assert cats == [4, 7] and len(pset.proposals) == 2
    p = pset.proposals[0]
    assert p.box == (10, 10, 30, 30) and p.rgb_crop.shape == (32, 32, 3) and p.depth_crop.dtype == np.uint16
    assert p.depth_crop.max() == 800 and p.depth_crop[0, 0] == 0  # the margin is outside the mask
    assert np.allclose(p.points[:, 2], 0.8)
    with pytest.raises(ValueError, match="instance"):
        gt_proposal_set(VideoFrame(index=0, color=color, depth=depth), intr)
