"""Depth-Net pretraining on virtual depth views, model-level prediction by averaging views, RGB pretraining."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from services.trainer.pretrain import (
    MeshViews,
    PretrainConfig,
    RGBPretrainConfig,
    evaluate_views,
    load_views,
    pretrain_depth,
    pretrain_rgb_synthetic,
    render_synthetic_rgb,
    synthetic_rgb_categories,
)

torch.set_num_threads(1)


def fake_view(k: int, v: int, side: int, rng) -> np.ndarray:
    """Class 0: a dome, 1: a flat box, 2: a wedge; the view index turns the object a little."""
    yy, xx = np.mgrid[0:side, 0:side].astype(np.float32) / side - 0.5
    a = v * 2 * np.pi / 30
    xr = xx * np.cos(a) - yy * np.sin(a)
    yr = xx * np.sin(a) + yy * np.cos(a)
    if k == 0:
        r = np.sqrt(xx**2 + yy**2)
        m = r < 0.35
        d = 1.2 - 0.3 * np.sqrt(np.clip(0.35**2 - r**2, 0, None)) / 0.35
    elif k == 1:
        m = (np.abs(xr) < 0.3) & (np.abs(yr) < 0.2)
        d = np.full_like(xx, 1.1)
    else:
        m = (np.abs(xr) < 0.3) & (np.abs(yr) < 0.3)
        d = 1.2 + 0.5 * xr
    return ((d + rng.normal(0, 0.002, d.shape)) * m).astype(np.float32)


def write_views(root: Path, classes=("dome", "box", "wedge"), meshes=4, views=30, side=32) -> Path:
    rng = np.random.default_rng(0)
    for k, c in enumerate(classes):
        (root / c).mkdir(parents=True)
        for i in range(meshes):
            np.save(
                root / c / f"{c}_{i:04d}.npy", np.stack([fake_view(k, v, side, rng) for v in range(views)])
            )
    return root


def test_load_views_splits_meshes_per_class(tmp_path: Path):
    vs = load_views(write_views(tmp_path / "views"), held_out_fraction=0.25)
    assert vs.classes == ["box", "dome", "wedge"]
    assert len(vs.test) == 3 and len(vs.train) == 9
    assert not {m.name for m in vs.train} & {m.name for m in vs.test}
    with pytest.raises(ValueError, match="views"):
        load_views(tmp_path / "nope")


def test_explicit_train_test_folders(tmp_path: Path):
    write_views(tmp_path / "v" / "train", meshes=2, views=3)
    write_views(tmp_path / "v" / "test", meshes=1, views=3)
    vs = load_views(tmp_path / "v")
    assert len(vs.train) == 6 and len(vs.test) == 3


class FixedNet(nn.Module):
    """classify() returns preset per-view logits (to check the model-level average)."""

    def __init__(self, logits: np.ndarray):
        super().__init__()
        self.logits = torch.tensor(logits, dtype=torch.float32)
        self.i = 0

    def classify(self, x):
        out = self.logits[self.i : self.i + len(x)]
        self.i += len(x)
        return out


def test_model_prediction_is_the_average_of_its_views(tmp_path: Path):
    arr = np.zeros((5, 8, 8), np.float32)
    np.save(tmp_path / "m.npy", arr)
    # 5 views, true class 0: only 2 views vote 0 but confidently; 3 views lean weakly to 1
    logits = np.array([[6, 0], [6, 0], [0, 0.5], [0, 0.5], [0, 0.5]])
    metrics = evaluate_views(FixedNet(logits), [MeshViews(0, "m", tmp_path / "m.npy")], input_size=32)
    assert metrics["view_acc"] == pytest.approx(0.4)
    assert metrics["model_acc"] == 1.0


def test_pretraining_lowers_the_loss_and_reports_accuracy(tmp_path: Path):
    vs = load_views(write_views(tmp_path / "views"), held_out_fraction=0.25)
    cfg = PretrainConfig(batch_size=16, lr=0.01, lr_step=100, iterations=40)
    res = pretrain_depth(vs, "lite", cfg)
    assert np.mean(res.losses[-8:]) < np.mean(res.losses[:8]) * 0.7
    assert set(res.metrics) >= {"view_acc", "model_acc"}
    assert res.metrics["model_acc"] >= 2 / 3 and res.metrics["view_acc"] > 0.5
    assert res.model.depth.fc8.out_features == 3


def test_virtual_views_from_the_synthetic_world_feed_pretraining(tmp_path: Path):
    synth = pytest.importorskip("synth.views")
    from services.trainer.pretrain import views_to_input
    from synth.meshes import box, ellipsoid

    cfg = synth.VirtualCameraConfig(rolls_deg=(240.0,), yaw_step_deg=120.0, map_size_px=500, out_size_px=64)
    v = synth.virtual_depth_views(box((0.2, 0.1, 0.05)), num_points=2000, config=cfg)
    assert v.ndim == 3 and v.dtype == np.float32 and (v > 0).any()
    x = views_to_input(v, 64)
    assert x.shape == (len(v), 1, 64, 64) and torch.isfinite(x).all()
    del ellipsoid


def test_synthetic_rgb_pretraining_learns_categories():
    cats = synthetic_rgb_categories()
    assert len(cats) >= 100 and len(set(cats)) == len(cats)
    img = render_synthetic_rgb(cats[0], 64, np.random.default_rng(0))
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and (img.sum(2) == 0).any() and img.max() > 0
    from common.model.nets import build_model

    m = build_model("lite", ["x"])
    before = {k: v.clone() for k, v in m.rgb.state_dict().items()}
    out = pretrain_rgb_synthetic(m, RGBPretrainConfig(batch_size=16, iterations=30, num_categories=6))
    assert out["rgb_synthetic_acc"] > 1 / 6 + 0.15  # well above chance after a few dozen steps
    assert any(not torch.equal(before[k], v) for k, v in m.rgb.state_dict().items())


def test_npz_views_as_written_by_synth_views(tmp_path: Path):
    src = write_views(tmp_path / "npy", meshes=2, views=6)
    dst = tmp_path / "npz"
    for f in src.rglob("*.npy"):
        (dst / f.parent.name).mkdir(parents=True, exist_ok=True)
        np.savez_compressed(dst / f.parent.name / (f.stem + ".npz"), depth=np.load(f))
    vs = load_views(dst, held_out_fraction=0.5)
    assert len(vs.train) == 3 and vs.train[0].load().shape == (6, 32, 32)
    res = pretrain_depth(vs, "lite", PretrainConfig(batch_size=8, iterations=3, views_per_draw=4))
    assert len(res.losses) == 3 and "model_acc" in res.metrics
