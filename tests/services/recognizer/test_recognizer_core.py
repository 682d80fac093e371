"""Recognizer core: results per proposal, unusable proposals, label / confidence maps, cloud, features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.masks import rle_encode
from common.messages import Proposal, RLEMask
from common.model.checkpoint import save_checkpoint
from common.model.nets import build_model
from services.recognizer.core import DEFAULT_VERSION_UNTRAINED, Recognizer, RecognizerConfig
from synth.proposals import make_proposal as _make_proposal
from synth.proposals import make_set

torch.set_num_threads(1)
H, W, S = 48, 64, 32


def make_proposal(i: int, box: tuple[int, int, int, int], seed: int = 0, **over) -> Proposal:
    return _make_proposal(i, box, seed, (H, W), S, **over)


@pytest.fixture(scope="module")
def rec() -> Recognizer:
    return Recognizer(RecognizerConfig(arch="lite", cloud=True, batch_size=4))


def test_default_model_result_fields(rec: Recognizer) -> None:
    pset = make_set([make_proposal(i, (4 + 10 * i, 4, 12 + 10 * i, 20)) for i in range(5)])
    res = rec.recognize(pset)
    assert res.model_version == DEFAULT_VERSION_UNTRAINED and res.model_is_default is True
    assert res.classes == list(rec.config.classes) and len(res.classes) == 10
    assert [r.index for r in res.results] == list(range(5))
    for r in res.results:
        assert r.usable and r.reason == ""
        assert len(r.probabilities) == 10
        assert abs(sum(r.probabilities) - 1.0) < 1e-5
        assert r.class_index == int(np.argmax(r.probabilities))
        assert r.class_name == res.classes[r.class_index]
        assert r.probability == pytest.approx(max(r.probabilities))
    assert res.label_map.shape == (H, W) and res.label_map.dtype == np.uint8
    r0 = res.results[0]
    assert res.label_map[10, 6] == r0.class_index + 1
    assert res.confidence_map[10, 6] == round(r0.probability * 255)
    assert res.label_map[40, 60] == 0 and res.confidence_map[40, 60] == 0
    assert res.cloud.shape == (5 * 50, 5) and res.cloud.dtype == np.float32
    assert set(np.unique(res.cloud[:, 3])) == {r.class_index + 1 for r in res.results}


def test_overlaps_go_to_the_more_confident(rec: Recognizer) -> None:
    a = make_proposal(0, (0, 0, 40, 40), seed=1)
    b = make_proposal(1, (20, 20, 60, 46), seed=2)
    res = rec.recognize(make_set([a, b]))
    pa, pb = res.results[0].probability, res.results[1].probability
    assert pa != pb
    winner = res.results[0] if pa > pb else res.results[1]
    assert res.label_map[30, 30] == winner.class_index + 1
    assert res.confidence_map[30, 30] == round(max(pa, pb) * 255)
    # order must not matter
    res2 = rec.recognize(make_set([b, a]))
    assert np.array_equal(res.label_map, res2.label_map)


def unchecked(i: int, **over) -> Proposal:
    """A proposal the contract would refuse at the bus (tests/common/test_limits.py), built in process."""
    return Proposal.model_construct(**{**dict(make_proposal(i, (2, 2, 20, 20))), "index": i, **over})


def test_unusable_proposals_are_reported(rec: Recognizer) -> None:
    good = make_proposal(0, (2, 2, 20, 20))
    empty = make_proposal(1, (2, 2, 20, 20), mask=RLEMask(size=(H, W), counts=np.array([H * W], np.uint32)))
    zero = unchecked(2, rgb_crop=np.zeros((0, 0, 3), np.uint8), depth_crop=np.zeros((0, 0), np.uint16))
    dtype = unchecked(3, depth_crop=np.ones((S, S), np.float32))
    shape = unchecked(4, rgb_crop=np.ones((S, S + 2, 3), np.uint8))
    blank = make_proposal(
        5, (2, 2, 20, 20), rgb_crop=np.zeros((S, S, 3), np.uint8), depth_crop=np.zeros((S, S), np.uint16)
    )
    wrong_size = unchecked(6, mask=rle_encode(np.ones((10, 10), bool)))
    props = [good, empty, zero, dtype, shape, blank, wrong_size]
    res = rec.recognize(make_set([good]).model_copy(update={"proposals": props}))
    assert len(res.results) == 7  # none dropped
    by = {r.index: r for r in res.results}
    assert by[0].usable and by[0].class_index >= 0
    expect = {1: "empty mask", 2: "zero-size", 3: "dtype", 4: "shape", 5: "blank", 6: "mask size"}
    for i, word in expect.items():
        assert not by[i].usable, i
        assert word in by[i].reason, (i, by[i].reason)
        assert by[i].class_index == -1 and by[i].probabilities == []
    # only the usable proposal painted the map
    assert set(np.unique(res.label_map)) == {0, by[0].class_index + 1}


def test_mixed_crop_sizes_and_empty_set(rec: Recognizer) -> None:
    big = make_proposal(
        0,
        (2, 2, 20, 20),
        rgb_crop=np.full((80, 80, 3), 100, np.uint8),
        depth_crop=np.full((80, 80), 800, np.uint16),
    )
    small = make_proposal(1, (30, 2, 50, 20))
    res = rec.recognize(make_set([big, small]))
    assert all(r.usable for r in res.results)
    res = rec.recognize(make_set([]))
    assert res.results == [] and res.label_map.sum() == 0 and res.cloud.shape == (0, 5)


def test_cloud_in_world_frame_with_pose(rec: Recognizer) -> None:
    p = make_proposal(0, (2, 2, 20, 20))
    pose = [[1, 0, 0, 1.0], [0, 1, 0, 2.0], [0, 0, 1, 3.0], [0, 0, 0, 1]]
    cam = rec.recognize(make_set([p])).cloud
    world = rec.recognize(make_set([p], pose=pose)).cloud
    assert np.allclose(world[:, :3], cam[:, :3] + np.float32([1, 2, 3]), atol=1e-5)


def test_track_fusion_averages_the_views_of_one_object() -> None:
    rec = Recognizer(RecognizerConfig(arch="lite", seed=3))
    pose = np.eye(4).tolist()
    moved = [[1, 0, 0, 0.05], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # camera 5 cm to the right
    first = make_proposal(0, (2, 2, 20, 20), seed=1)
    # the same object from the moved camera: 5 cm further left in the camera frame, other pixels
    second = make_proposal(0, (6, 2, 24, 20), seed=2, centroid=(-0.05, 0.0, 0.8))
    far = make_proposal(1, (40, 30, 60, 44), seed=3, centroid=(0.3, 0.1, 0.9))
    r1 = rec.recognize(make_set([first], pose=pose)).results[0]
    assert (r1.track_id, r1.views) == (0, 1) and r1.probabilities == r1.frame_probabilities
    res = rec.recognize(make_set([second, far], seq=1, pose=moved)).results
    assert [(r.track_id, r.views) for r in res] == [(0, 2), (1, 1)]
    mean = (np.array(r1.frame_probabilities) + np.array(res[0].frame_probabilities)) / 2
    np.testing.assert_allclose(res[0].probabilities, mean, atol=1e-6)
    assert res[0].probability == pytest.approx(mean.max(), abs=1e-6) and res[0].class_index == int(
        mean.argmax()
    )
    assert rec.counters["fused"] == 1
    # another video starts a fresh memory; without a pose, or with fusion off, every frame stands alone
    other = make_set([second], seq=2, pose=moved).model_copy(update={"video": "other"})
    assert rec.recognize(other).results[0].views == 1
    alone = rec.recognize(make_set([second], seq=3)).results[0]
    assert (alone.track_id, alone.views, alone.frame_probabilities) == (-1, 1, [])
    off = Recognizer(RecognizerConfig(arch="lite", seed=3, track_fusion=False))
    off.recognize(make_set([first], pose=pose))
    assert off.recognize(make_set([second], seq=1, pose=moved)).results[0].views == 1
    with pytest.raises(ValueError, match="track_radius_m"):
        RecognizerConfig(track_radius_m=0)


def test_features_api(rec: Recognizer) -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (5, S, S, 3), dtype=np.uint8)
    depth = np.full((5, S, S), 800, np.uint16)
    f = rec.features(rgb, depth, 0.001)
    assert f.shape == (5, 512) and f.dtype == np.float16
    # batching does not change the answer
    assert np.allclose(f[:2], rec.features(rgb[:2], depth[:2], 0.001), atol=1e-3)
    with pytest.raises(ValueError, match="depth_crops"):
        rec.features(rgb, depth.astype(np.float32), 0.001)
    with pytest.raises(ValueError, match="rgb_crops"):
        rec.features(rgb[..., :2], depth, 0.001)


def test_cpu_determinism_same_seed() -> None:
    pset = make_set([make_proposal(i, (2 + 8 * i, 2, 8 + 8 * i, 20)) for i in range(3)])
    a = Recognizer(RecognizerConfig(arch="lite", seed=5)).recognize(pset)
    b = Recognizer(RecognizerConfig(arch="lite", seed=5)).recognize(pset)
    assert [r.probabilities for r in a.results] == [r.probabilities for r in b.results]
    assert np.array_equal(a.label_map, b.label_map)


def test_trained_checkpoint_is_not_default(tmp_path) -> None:
    torch.manual_seed(9)
    m = build_model("lite", ["x", "y"])
    save_checkpoint(m, tmp_path / "v1.pt", {"version": "v0001", "rgb_init": "synthetic"})
    rec = Recognizer(RecognizerConfig(arch="lite", checkpoint=str(tmp_path / "v1.pt")))
    res = rec.recognize(make_set([make_proposal(0, (2, 2, 20, 20))]))
    assert res.model_version == "v0001" and res.model_is_default is False
    assert res.classes == ["x", "y"] and len(res.results[0].probabilities) == 2
    # a pretrained-only checkpoint is still the default model, and says so
    save_checkpoint(m, tmp_path / "pre.pt", {"kind": "depth-pretrain"})
    pre = Recognizer(RecognizerConfig(arch="lite", checkpoint=str(tmp_path / "pre.pt")))
    res = pre.recognize(make_set([make_proposal(0, (2, 2, 20, 20))]))
    assert res.model_is_default is True and res.model_version == "pre"


def test_stage_and_rollback_switch_between_calls(tmp_path) -> None:
    rec = Recognizer(RecognizerConfig(arch="lite"))
    save_checkpoint(build_model("lite", ["x", "y"]), tmp_path / "m.pt", {"version": "v0002"})
    slot = rec.load_slot(tmp_path / "m.pt")
    pset = make_set([make_proposal(0, (2, 2, 20, 20))])
    assert rec.recognize(pset).model_version == DEFAULT_VERSION_UNTRAINED
    rec.stage(slot)
    assert rec.model_version == DEFAULT_VERSION_UNTRAINED  # not before the next batch
    assert rec.recognize(pset).model_version == "v0002"
    rec.rollback()
    res = rec.recognize(pset)
    assert res.model_version == DEFAULT_VERSION_UNTRAINED and res.model_is_default
    with pytest.raises(ValueError, match="recognizer.arch"):
        RecognizerConfig(arch="big")


def _maps_by_runs(pset, results, usable, hw):
    """The label / confidence maps painted run by run in column-major order (the previous implementation)."""
    h, w = hw
    labels, conf = np.zeros(h * w, np.uint8), np.zeros(h * w, np.uint8)
    for i in sorted(usable, key=lambda i: results[i].probability):
        counts = np.asarray(pset.proposals[i].mask.counts, np.int64)
        bounds = np.concatenate(([0], np.cumsum(counts)))
        for s, e in zip(bounds[1:-1:2], bounds[2::2], strict=True):
            labels[s:e] = min(results[i].class_index + 1, 255)
            conf[s:e] = int(round(results[i].probability * 255))
    return labels.reshape(w, h).T, conf.reshape(w, h).T


def test_vectorised_maps_equal_painting_run_by_run(rec: Recognizer) -> None:
    rng = np.random.default_rng(5)
    props = []
    for i in range(8):  # overlapping, irregular masks (several runs per column), one empty box edge case
        x0, y0 = int(rng.integers(0, W - 20)), int(rng.integers(0, H - 20))
        box = (x0, y0, x0 + int(rng.integers(8, 20)), y0 + int(rng.integers(8, 20)))
        m = np.zeros((H, W), bool)
        m[box[1] : box[3], box[0] : box[2]] = rng.random((box[3] - box[1], box[2] - box[0])) > 0.3
        props.append(make_proposal(i, box, seed=i, mask=rle_encode(m)))
    pset = make_set(props)
    res = rec.recognize(pset)
    usable = [i for i, r in enumerate(res.results) if r.usable]
    assert len(usable) == 8
    labels, conf = _maps_by_runs(pset, res.results, usable, (H, W))
    assert np.array_equal(res.label_map, labels) and np.array_equal(res.confidence_map, conf)
    assert res.label_map.flags.c_contiguous and (res.label_map > 0).sum() > 0


def test_inference_model_is_fused_and_gives_the_unfused_outputs() -> None:
    torch.manual_seed(0)
    plain = build_model("lite", ["a", "b", "c"]).eval()
    fused = Recognizer(RecognizerConfig(arch="lite", classes=["a", "b", "c"], seed=0)).active.model
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    r, d = torch.randn(5, 3, 64, 64), torch.randn(5, 1, 64, 64)
    with torch.inference_mode():
        assert torch.allclose(fused(r, d), plain(r, d), atol=1e-5)
