"""Networks: Depth-Net against the paper's Table 1, fusion, checkpoints, VGG16 import, determinism."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from common.model.checkpoint import (
    CheckpointError,
    import_torchvision_vgg16,
    load_checkpoint,
    save_checkpoint,
)
from common.model.nets import (
    DepthNet,
    LiteDepthNet,
    LiteRGBNet,
    TwoStreamNet,
    VGG16RGBNet,
    build_model,
    caffe_pool_out,
)
from common.model.preprocess import prepare_batch

torch.set_num_threads(1)
CLASSES = ["bottles", "cans", "chains"]


@pytest.fixture(scope="module")
def paper() -> TwoStreamNet:
    torch.manual_seed(0)
    return build_model("paper", CLASSES).eval()


# --- Table 1, computed here by hand: (name, kernel, out channels, stride, pad, group) ---
TABLE1_CONV = [
    ("conv1", 5, 128, 2, 2, 1),
    ("conv2", 5, 256, 1, 2, 1),
    ("conv3", 3, 384, 1, 1, 2),
    ("conv4", 3, 512, 1, 1, 1),
    ("conv5", 3, 512, 1, 1, 1),
]


def _caffe_pool(n: int, k: int, s: int, p: int) -> int:
    # Caffe: ceil((n + 2p - k) / s) + 1, minus one if the last window starts in the right padding
    out = -(-(n + 2 * p - k) // s) + 1
    return out - 1 if (out - 1) * s >= n + p else out


def test_depthnet_layer_shapes_match_table1(paper: TwoStreamNet) -> None:
    d = paper.depth
    assert isinstance(d, DepthNet)
    # expected sides at 224 from the table: conv1 s2 p2 k5 -> 112; pool1 k3 s2 p1 -> 57; conv2 same -> 57;
    # pool2 k3 s2 p2 -> 30; conv3 -> 30; pool3 -> 16; conv4, conv5 -> 16; pool5 -> 9
    assert (224 + 4 - 5) // 2 + 1 == 112
    assert [
        _caffe_pool(112, 3, 2, 1),
        _caffe_pool(57, 3, 2, 2),
        _caffe_pool(30, 3, 2, 2),
        _caffe_pool(16, 3, 2, 2),
    ] == [57, 30, 16, 9]
    expected = {
        "conv1": (128, 112, 112),
        "pool1": (128, 57, 57),
        "norm1": (128, 57, 57),
        "conv2": (256, 57, 57),
        "pool2": (256, 30, 30),
        "norm2": (256, 30, 30),
        "conv3": (384, 30, 30),
        "pool3": (384, 16, 16),
        "conv4": (512, 16, 16),
        "conv5": (512, 16, 16),
        "pool5": (512, 9, 9),
    }
    seen: dict[str, tuple[int, ...]] = {}
    hooks = [
        getattr(d, n).register_forward_hook(lambda m, i, o, n=n: seen.__setitem__(n, tuple(o.shape[1:])))
        for n in expected
    ]
    x = torch.rand(1, 1, 224, 224)
    with torch.inference_mode():
        f = d(x)
        logits = d.fc8(f)
    for h in hooks:
        h.remove()
    assert seen == expected
    assert f.shape == (1, 4096) and d.feature_dim == 4096
    assert logits.shape == (1, d.fc8.out_features)
    # Table 1's other parameters
    for name, k, c_out, s, p, g in TABLE1_CONV:
        conv = getattr(d, name)
        assert (conv.kernel_size, conv.out_channels, conv.stride, conv.padding, conv.groups) == (
            (k, k),
            c_out,
            (s, s),
            (p, p),
            g,
        )
    for name in ("norm1", "norm2"):
        lrn = getattr(d, name)
        assert (lrn.size, lrn.alpha, lrn.beta) == (5, 5e-4, 0.75)
    assert (d.pool1.kernel_size, d.pool1.stride, d.pool1.padding) == (3, 2, 1)
    for name in ("pool2", "pool3", "pool5"):
        pool = getattr(d, name)
        assert (pool.kernel_size, pool.stride, pool.padding) == (3, 2, 2)
    assert d.drop6.p == 0.5 and d.drop7.p == 0.5


def test_depthnet_parameter_counts_match_table1(paper: TwoStreamNet) -> None:
    d = paper.depth
    c_in = 1
    expected = {}
    for name, k, c_out, _s, _p, g in TABLE1_CONV:
        expected[name] = c_out * (c_in // g) * k * k + c_out
        c_in = c_out
    assert expected == {
        "conv1": 3_328,
        "conv2": 819_456,
        "conv3": 442_752,
        "conv4": 1_769_984,
        "conv5": 2_359_808,
    }
    expected["fc6"] = 512 * 9 * 9 * 4096 + 4096
    expected["fc7"] = 4096 * 4096 + 4096
    expected["fc8"] = 4096 * d.fc8.out_features + d.fc8.out_features
    assert expected["fc6"] == 169_873_408 and expected["fc7"] == 16_781_312
    got = {n: sum(p.numel() for p in getattr(d, n).parameters()) for n in expected}
    assert got == expected
    assert sum(p.numel() for p in d.parameters()) == sum(expected.values())


def test_vgg16_rgbnet_layout(paper: TwoStreamNet) -> None:
    rgb = paper.rgb
    assert isinstance(rgb, VGG16RGBNet) and rgb.feature_dim == 4096
    convs = [m for m in rgb.features if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 13
    # VGG16 (config D) without the 1000-way fc8: 14,714,688 conv + 102,764,544 fc6 + 16,781,312 fc7
    assert sum(p.numel() for p in rgb.parameters()) == 14_714_688 + 102_764_544 + 16_781_312
    assert paper.fusion.in_features == 8192 and paper.fusion.out_features == len(CLASSES)


def test_paper_fused_output_sums_to_one_and_features(paper: TwoStreamNet) -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (1, 224, 224, 3), dtype=np.uint8)
    depth = np.full((1, 224, 224), 800, np.uint16)
    r, d = prepare_batch(rgb, depth, 0.001, 224)
    with torch.inference_mode():
        f_rgb, f_d = paper.features(r, d)
        p = torch.softmax(paper.fusion(torch.cat([f_rgb, f_d], 1)), 1)
    assert f_rgb.shape == (1, 4096) and f_d.shape == (1, 4096)
    assert p.shape == (1, len(CLASSES))
    assert torch.all(p >= 0)
    assert math.isclose(float(p.sum()), 1.0, rel_tol=1e-5)


def test_lite_interface_and_fused_sum() -> None:
    torch.manual_seed(0)
    m = build_model("lite", CLASSES).eval()
    assert isinstance(m.rgb, LiteRGBNet) and isinstance(m.depth, LiteDepthNet)
    assert m.input_size == 64 and m.feature_dims == (256, 256)
    r, d = torch.randn(5, 3, 64, 64), torch.randn(5, 1, 64, 64)
    with torch.inference_mode():
        p = torch.softmax(m(r, d), 1)
        f_rgb, f_d = m.features(r, d)
    assert p.shape == (5, 3)
    assert torch.allclose(p.sum(1), torch.ones(5), atol=1e-6)
    assert f_rgb.shape == (5, 256) and f_d.shape == (5, 256)
    assert m.depth.fc8.in_features == 256
    assert m.rgb_head.in_features == 256 and m.depth_head.in_features == 256 and m.fusion.in_features == 512


def test_caffe_pool_sizes_against_formula() -> None:
    for n in range(5, 60):
        for p in (0, 1, 2):
            assert caffe_pool_out(n, 3, 2, p) == _caffe_pool(n, 3, 2, p)


def test_cpu_determinism_fixed_seed() -> None:
    x_r, x_d = (
        torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(1)),
        torch.randn(2, 1, 64, 64),
    )
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        m = build_model("lite", CLASSES).eval()
        with torch.inference_mode():
            outs.append(m(x_r, x_d))
    assert torch.equal(outs[0], outs[1])
    torch.manual_seed(124)
    other = build_model("lite", CLASSES).eval()
    with torch.inference_mode():
        assert not torch.equal(other(x_r, x_d), outs[0])


def test_checkpoint_roundtrip_lite(tmp_path) -> None:
    torch.manual_seed(3)
    m = build_model("lite", CLASSES).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(m, path, {"version": "v7", "rgb_init": "synthetic"})
    m2, meta = load_checkpoint(path)
    assert meta["version"] == "v7" and meta["rgb_init"] == "synthetic"
    assert meta["arch"] == "lite" and meta["classes"] == CLASSES and meta["input_size"] == 64
    assert not m2.training
    r, d = torch.randn(2, 3, 64, 64), torch.randn(2, 1, 64, 64)
    with torch.inference_mode():
        assert torch.equal(m(r, d), m2(r, d))
    # bytes work too (weights fetched over the bus)
    buf = io.BytesIO()
    save_checkpoint(m, buf, {"version": "v8"})
    m3, meta3 = load_checkpoint(buf.getvalue())
    assert meta3["version"] == "v8"
    with pytest.raises(CheckpointError, match="format"):
        torch.save({"hello": 1}, tmp_path / "bad.pt")
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(b"not a checkpoint")


def _random_torchvision_vgg16_state_dict() -> dict[str, torch.Tensor]:
    """torchvision's vgg16 key layout, random values, built without torchvision."""
    g = torch.Generator().manual_seed(0)
    sd: dict[str, torch.Tensor] = {}
    c_in, idx = 3, 0
    for v in (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"):
        if v == "M":
            idx += 1
            continue
        sd[f"features.{idx}.weight"] = torch.randn(v, c_in, 3, 3, generator=g) * 0.01
        sd[f"features.{idx}.bias"] = torch.randn(v, generator=g) * 0.01
        c_in, idx = v, idx + 2
    for i, (o, n) in {0: (4096, 25088), 3: (4096, 4096), 6: (1000, 4096)}.items():
        # random rank-one matrices: random values at a fraction of the cost of 100M normal draws
        sd[f"classifier.{i}.weight"] = torch.randn(o, 1, generator=g) * torch.randn(1, n, generator=g) * 0.01
        sd[f"classifier.{i}.bias"] = torch.randn(o, generator=g) * 0.01
    return sd


def test_import_torchvision_vgg16(paper: TwoStreamNet) -> None:
    sd = _random_torchvision_vgg16_state_dict()
    report = import_torchvision_vgg16(paper, sd)
    assert report["ignored"] == ["classifier.6.bias", "classifier.6.weight"]
    assert len(report["loaded"]) == 13 * 2 + 4
    assert torch.equal(paper.rgb.features[28].weight, sd["features.28.weight"])
    assert torch.equal(paper.rgb.fc6.weight, sd["classifier.0.weight"])
    assert torch.equal(paper.rgb.fc7.bias, sd["classifier.3.bias"])
    bad = dict(sd)
    bad["features.0.weight"] = torch.zeros(64, 1, 3, 3)
    with pytest.raises(CheckpointError, match=r"features\.0\.weight"):
        import_torchvision_vgg16(paper.rgb, bad)
    with pytest.raises(CheckpointError, match="VGG16 weights fit only"):
        import_torchvision_vgg16(build_model("lite", CLASSES), sd)
