"""The self-supervised trainer (services.trainer.selfsup); track linking itself: tests/common/test_tracks.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.model.nets import build_model
from services.trainer.selfsup import SelfSupConfig, nt_xent, positive_pairs, train_selfsup


def test_nt_xent_matches_a_hand_computed_case():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    b = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    # view 0: positive sim 1 (view 2), negatives view 1 (0) and view 3 (0); temperature 1
    expect = -math.log(math.e / (math.e + 1 + 1))
    assert float(nt_xent(a, b, 1.0)) == pytest.approx(expect, rel=1e-6)
    # swapping the partners makes every positive orthogonal: a larger loss
    assert float(nt_xent(a, b.flip(0), 1.0)) > float(nt_xent(a, b, 1.0))


def test_positive_pairs_take_two_frames_of_one_track():
    tracks = np.array([0, 0, 0, 1, 1, 2])
    frames = np.array([0, 1, 2, 0, 1, 0])
    pairs = positive_pairs(tracks, frames, 3, np.random.default_rng(1))
    assert sorted(tracks[pairs[:, 0]].tolist()) == [0, 1, 2]
    for i, j in pairs:
        assert tracks[i] == tracks[j]
        if tracks[i] != 2:  # tracks with several members pair two different frames
            assert frames[i] != frames[j]
        else:
            assert i == j
    with pytest.raises(ValueError, match="tracks"):
        positive_pairs(np.zeros(4, int), np.arange(4), 2, np.random.default_rng(0))


def _crops(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two kinds of synthetic object (a red square, a blue disc-ish blob) with matching depth."""
    rgb = np.zeros((n, 32, 32, 3), np.uint8)
    depth = np.zeros((n, 32, 32), np.uint16)
    kind = np.arange(n) % 4
    for i in range(n):
        s = 6 + 2 * kind[i]
        rgb[i, 16 - s : 16 + s, 16 - s : 16 + s, kind[i] % 3] = 200
        depth[i, 16 - s : 16 + s, 16 - s : 16 + s] = 900 + 10 * kind[i] + rng.integers(0, 3, (2 * s, 2 * s))
    return rgb, depth, kind


def test_train_selfsup_lowers_the_loss_and_keeps_heads():
    rng = np.random.default_rng(0)
    rgb, depth, kind = _crops(24, rng)
    torch.manual_seed(0)
    model = build_model("lite", ["a", "b"], input_size=32)
    fusion = model.fusion.weight.detach().clone()
    rgb_w = model.rgb.fc.weight.detach().clone()
    cfg = SelfSupConfig(iterations=30, batch_tracks=4, lr=0.05, seed=0)
    res = train_selfsup(model, rgb, depth, 0.001, kind, np.arange(24) // 4, cfg)
    assert len(res.losses) == 30 and res.tracks == 4 and res.crops == 24
    assert np.mean(res.losses[-5:]) < np.mean(res.losses[:5])
    assert torch.equal(model.fusion.weight, fusion)  # the heads are not the self-supervised part
    assert not torch.equal(model.rgb.fc.weight, rgb_w)
    assert not model.training
    with pytest.raises(ValueError, match="lengths differ"):
        train_selfsup(model, rgb, depth, 0.001, kind[:3], np.arange(24), cfg)


def test_demo_selfsup_stage_links_tracks_on_a_tiny_video(tmp_path):
    """The demo's wiring: segment a generated training video, link tracks, train a few iterations."""
    from types import SimpleNamespace

    from synth import generate_video
    from weaksight.demo.pretrain import selfsup_stage, unlabelled_training_crops

    generate_video(
        tmp_path / "train" / "cans_00",
        split="train",
        categories=["cans"],
        num_objects=3,
        num_frames=3,
        seed=3,
        width=320,
        height=180,
    )
    d = unlabelled_training_crops(tmp_path)
    n = len(d["rgb"])
    assert n >= 3 and d["rgb"].shape[1:] == (96, 96, 3) and d["depth"].shape == (n, 96, 96)
    assert len(np.unique(d["tracks"])) < n  # still objects seen in several frames share a track
    torch.manual_seed(0)
    model = build_model("lite", ["a", "b"])
    cfg = SimpleNamespace(pretrain_selfsup_iterations=3, selfsup_frame_stride=1, seed=0)
    info = selfsup_stage(model, cfg, tmp_path)
    assert info["iterations"] == 3 and info["crops"] == n and info["loss_last"] is not None
