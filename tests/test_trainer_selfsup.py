"""Track linking (common.tracks) and the self-supervised trainer (services.trainer.selfsup)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from common.model.nets import build_model
from common.tracks import link_tracks, link_videos, world_centroid
from services.trainer.selfsup import SelfSupConfig, nt_xent, positive_pairs, train_selfsup


def test_world_centroid_applies_the_pose():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert np.allclose(world_centroid([1.0, 0.0, 0.0], T), [1.0, 3.0, 3.0])
    assert np.allclose(world_centroid([1.0, 0.0, 0.0], None), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="pose"):
        world_centroid([0, 0, 0], np.eye(3))


def test_link_tracks_follows_still_objects_and_never_joins_one_frame():
    rng = np.random.default_rng(0)
    objects = np.array([[0.0, 0.0, 0.0], [0.10, 0.0, 0.0], [0.0, 0.2, 0.0]])
    frames, cents, truth = [], [], []
    for f in range(6):
        for k in rng.permutation(3):
            if f == 3 and k == 2:
                continue  # object 2 unseen in frame 3
            frames.append(f)
            cents.append(objects[k] + rng.normal(0, 0.005, 3))
            truth.append(k)
    t = link_tracks(frames, np.array(cents))
    truth = np.array(truth)
    assert len(np.unique(t)) == 3
    for k in range(3):  # one track per object, one object per track
        assert len(np.unique(t[truth == k])) == 1
    frames = np.array(frames)
    for tr in np.unique(t):
        assert len(frames[t == tr]) == len(np.unique(frames[t == tr]))
    # two proposals of one frame on the same spot still get two tracks
    t2 = link_tracks([0, 0, 1], np.zeros((3, 3)))
    assert t2[0] != t2[1] and t2[2] in (t2[0], t2[1])


def test_link_videos_keeps_tracks_inside_their_video():
    t = link_videos(["a", "a", "b", "b"], [0, 1, 0, 1], np.zeros((4, 3)))
    assert t[0] == t[1] and t[2] == t[3] and t[0] != t[2]
    with pytest.raises(ValueError, match="centroids"):
        link_tracks([0, 1], np.zeros((3, 3)))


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
