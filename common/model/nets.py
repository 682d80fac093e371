"""The multi-modal recognition DCNN in plain torch: RGB-Net, Depth-Net (the paper's Table 1), their fusion.

Two architectures share one interface (a stream maps a crop to a feature vector, `.feature_dim` says how long):

- ``paper``: RGB-Net = VGG16 with its softmax removed (fc7, 4096-d, 224x224 input); Depth-Net = Table 1 on a
  one-channel raw metric depth crop (fc7D, 4096-d). Fusion: fc8 over the concatenated 8192-d fc7 features.
- ``lite``: two small conv streams (64x64 input, 256-d each) for real time on a CPU, the paper's "lighter DCNN".

`TwoStreamNet.features` gives [fc7_RGB, fc7_D] for the labeler's GPC; `forward` gives fused logits (softmax is
applied by callers). The per-stream heads (`rgb_head`, `depth_head`) are the fc8 layers used in the paper's
training steps 1-2, where each stream is fine-tuned with its own softmax before the fusion layer is trained.

Pooling follows Caffe (the paper's framework): output size ceil((H + 2p - k) / s) + 1, less one when the last
window would start in the padding. PyTorch's MaxPool2d cannot pad 2 with a 3x3 kernel, so `CaffeMaxPool2d` pads
explicitly.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

# Table 1 of the paper (Depth-Net). LRN as in Caffe: alpha is divided by the window size, k = 1.
LRN_SIZE = 5
LRN_ALPHA = 5e-4
LRN_BETA = 0.75
LRN_K = 1.0
DROPOUT_P = 0.5  # fc6D / fc7D (and VGG16's fc6 / fc7)
PAPER_INPUT_SIZE = 224
PAPER_FEATURE_DIM = 4096
LITE_INPUT_SIZE = 64
LITE_FEATURE_DIM = 256

Arch = Literal["paper", "lite"]


def caffe_pool_out(size: int, kernel: int, stride: int, pad: int) -> int:
    """Caffe's pooling output size (ceil mode, last window must start inside image + left pad)."""
    out = int(math.ceil((size + 2 * pad - kernel) / stride)) + 1
    if pad > 0 and (out - 1) * stride >= size + pad:
        out -= 1
    return out


class CaffeMaxPool2d(nn.Module):
    """Max pooling with Caffe's output size and any padding (padding counts as -inf, as in Caffe)."""

    def __init__(self, kernel_size: int, stride: int, padding: int = 0):
        super().__init__()
        self.kernel_size, self.stride, self.padding = kernel_size, stride, padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, s, p = self.kernel_size, self.stride, self.padding
        h, w = x.shape[-2:]
        oh, ow = caffe_pool_out(h, k, s, p), caffe_pool_out(w, k, s, p)
        # right/bottom padding so that a floor-mode pool yields exactly Caffe's size (may be negative: crop)
        pr, pb = (ow - 1) * s + k - w - p, (oh - 1) * s + k - h - p
        x = F.pad(x, (p, pr, p, pb), value=float("-inf"))
        return F.max_pool2d(x, k, s)

    def extra_repr(self) -> str:
        return (
            f"kernel_size={self.kernel_size}, stride={self.stride}, padding={self.padding}, caffe_ceil=True"
        )


def xavier_init(module: nn.Module) -> None:
    """Xavier (Glorot) uniform weights and zero biases for every conv / linear layer, as the paper;
    norm layers get their defaults (weight 1, bias 0, fresh running statistics)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            m.reset_parameters()


# --------------------------------------------------------------------------------------------------- paper


# VGG16 configuration "D": numbers are conv widths (3x3, pad 1), "M" a 2x2 max pool.
VGG16_CFG: tuple[int | str, ...] = (
    64,
    64,
    "M",
    128,
    128,
    "M",
    256,
    256,
    256,
    "M",
    512,
    512,
    512,
    "M",
    512,
    512,
    512,
    "M",
)


class VGG16RGBNet(nn.Module):
    """VGG16 with the 1000-way classifier and softmax removed: (B, 3, 224, 224) -> fc7 (B, 4096).

    `features` has torchvision's layer indices (features.0 = conv1_1 ... features.28 = conv5_3), so an
    ImageNet state_dict maps onto it directly (see checkpoint.import_torchvision_vgg16).
    """

    input_size = PAPER_INPUT_SIZE

    def __init__(self, dropout: float = DROPOUT_P):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for v in VGG16_CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c_in, int(v), 3, padding=1), nn.ReLU(inplace=True)]
                c_in = int(v)
        self.features = nn.Sequential(*layers)  # (B, 512, 7, 7) at 224
        self.pool = nn.AdaptiveAvgPool2d((7, 7))  # identity at 224, as torchvision's
        self.fc6 = nn.Linear(512 * 7 * 7, 4096)
        self.drop6 = nn.Dropout(dropout)
        self.fc7 = nn.Linear(4096, 4096)
        self.drop7 = nn.Dropout(dropout)
        self.feature_dim = PAPER_FEATURE_DIM

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.features(x)).flatten(1)
        x = self.drop6(F.relu(self.fc6(x)))
        return self.drop7(F.relu(self.fc7(x)))


class DepthNet(nn.Module):
    """The paper's Depth-Net (Table 1) on a one-channel raw depth crop: (B, 1, 224, 224) -> fc7D (B, 4096).

    Shapes at 224x224 (Caffe pooling):
        conv1D 5x5/128 s2 p2   -> 128x112x112     pool1D 3x3 s2 p1 -> 128x57x57    norm1D LRN 5
        conv2D 5x5/256 p2      -> 256x57x57       pool2D 3x3 s2 p2 -> 256x30x30    norm2D LRN 5
        conv3D 3x3/384 p1 g2   -> 384x30x30       pool3D 3x3 s2 p2 -> 384x16x16
        conv4D 3x3/512 p1      -> 512x16x16
        conv5D 3x3/512 p1      -> 512x16x16       pool5D 3x3 s2 p2 -> 512x9x9
        fc6D 41472 -> 4096, dropout 0.5;  fc7D 4096 -> 4096, dropout 0.5;  fc8D 4096 -> c (pretraining head)
    ReLU follows every conv and fc layer (as Caffe-Net); pool precedes norm (as Caffe-Net).
    """

    input_size = PAPER_INPUT_SIZE

    def __init__(self, num_classes: int = 40, input_size: int = PAPER_INPUT_SIZE, dropout: float = DROPOUT_P):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 128, 5, stride=2, padding=2)
        self.pool1 = CaffeMaxPool2d(3, 2, 1)
        self.norm1 = nn.LocalResponseNorm(LRN_SIZE, LRN_ALPHA, LRN_BETA, LRN_K)
        self.conv2 = nn.Conv2d(128, 256, 5, stride=1, padding=2)
        self.pool2 = CaffeMaxPool2d(3, 2, 2)
        self.norm2 = nn.LocalResponseNorm(LRN_SIZE, LRN_ALPHA, LRN_BETA, LRN_K)
        self.conv3 = nn.Conv2d(256, 384, 3, stride=1, padding=1, groups=2)
        self.pool3 = CaffeMaxPool2d(3, 2, 2)
        self.conv4 = nn.Conv2d(384, 512, 3, stride=1, padding=1)
        self.conv5 = nn.Conv2d(512, 512, 3, stride=1, padding=1)
        self.pool5 = CaffeMaxPool2d(3, 2, 2)
        side = self.conv_output_side(input_size)
        self.fc6 = nn.Linear(512 * side * side, 4096)
        self.drop6 = nn.Dropout(dropout)
        self.fc7 = nn.Linear(4096, 4096)
        self.drop7 = nn.Dropout(dropout)
        self.fc8 = nn.Linear(4096, num_classes)  # fc8D: ModelNet pretraining head, unused by features()
        self.feature_dim = PAPER_FEATURE_DIM
        self.input_size = input_size

    @staticmethod
    def conv_output_side(input_size: int) -> int:
        s = (input_size + 2 * 2 - 5) // 2 + 1  # conv1D
        s = caffe_pool_out(s, 3, 2, 1)  # pool1D
        s = caffe_pool_out(s, 3, 2, 2)  # pool2D
        s = caffe_pool_out(s, 3, 2, 2)  # pool3D
        return caffe_pool_out(s, 3, 2, 2)  # pool5D

    def conv_features(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(self.pool1(F.relu(self.conv1(x))))
        x = self.norm2(self.pool2(F.relu(self.conv2(x))))
        x = self.pool3(F.relu(self.conv3(x)))
        x = F.relu(self.conv4(x))
        return self.pool5(F.relu(self.conv5(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv_features(x).flatten(1)
        x = self.drop6(F.relu(self.fc6(x)))
        return self.drop7(F.relu(self.fc7(x)))

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """fc8D logits, for pretraining on synthetic / ModelNet depth maps."""
        return self.fc8(self(x))


# ---------------------------------------------------------------------------------------------------- lite


def conv_bn(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def fuse_conv_bn_(model: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm that follows a conv (`conv_bn`) into the conv's weights, in place, for
    inference only (the model can no longer be trained). Same outputs to float rounding (~1e-8), one pass
    over each activation fewer: the lite nets run ~15% faster on a CPU core (measured)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    if model.training:
        raise ValueError("fuse_conv_bn_: the model must be in eval mode (running statistics are folded)")
    for mod in model.modules():
        if not isinstance(mod, nn.Sequential):
            continue
        for i in range(len(mod) - 1):
            conv, bn = mod[i], mod[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                mod[i], mod[i + 1] = fuse_conv_bn_eval(conv, bn), nn.Identity()
    return model


class _LiteStream(nn.Module):
    """Five 3x3 conv-BN-ReLU stages (each halves the side), global average pool, one fc: crop -> 256-d."""

    widths: tuple[int, ...] = (32, 64, 96, 128, 192)

    def __init__(self, in_channels: int, feature_dim: int = LITE_FEATURE_DIM, dropout: float = 0.2):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, w in enumerate(self.widths):
            layers.append(conv_bn(c, w, stride=2))  # 64 -> 32 -> 16 -> 8 -> 4 -> 2
            if i in (1, 2):  # one extra stride-1 conv at 16x16 and 8x8 where it is cheap
                layers.append(conv_bn(w, w, stride=1))
            c = w
        self.features = nn.Sequential(*layers)
        self.fc = nn.Linear(c, feature_dim)
        self.drop = nn.Dropout(dropout)
        self.feature_dim = feature_dim
        self.input_size = LITE_INPUT_SIZE

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.features(x).mean(dim=(2, 3))
        return self.drop(F.relu(self.fc(x)))


class LiteRGBNet(_LiteStream):
    """Small RGB stream: (B, 3, 64, 64) -> (B, 256)."""

    def __init__(self, feature_dim: int = LITE_FEATURE_DIM):
        super().__init__(3, feature_dim)


class LiteDepthNet(_LiteStream):
    """Small depth stream on the raw metric crop: (B, 1, 64, 64) -> (B, 256); `.fc8` for pretraining."""

    def __init__(self, num_classes: int = 40, feature_dim: int = LITE_FEATURE_DIM):
        super().__init__(1, feature_dim)
        self.fc8 = nn.Linear(feature_dim, num_classes)

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc8(self(x))


# ---------------------------------------------------------------------------------------------------- fusion


class TwoStreamNet(nn.Module):
    """RGB stream + depth stream, concatenated features, fc8 fusion (logits; callers apply the softmax)."""

    def __init__(self, arch: Arch, classes: list[str], rgb: nn.Module, depth: nn.Module, input_size: int):
        super().__init__()
        if not classes:
            raise ValueError("classes: need at least one class, got an empty list")
        self.arch = arch
        self.classes = list(classes)
        self.input_size = int(input_size)
        self.rgb = rgb
        self.depth = depth
        c = len(self.classes)
        self.rgb_head = nn.Linear(rgb.feature_dim, c)  # fc8_RGB, training step 2
        self.depth_head = nn.Linear(depth.feature_dim, c)  # fc8_D, training steps 1-2
        self.fusion = nn.Linear(rgb.feature_dim + depth.feature_dim, c)  # fc8 fusion, step 3

    @property
    def feature_dims(self) -> tuple[int, int]:
        return int(self.rgb.feature_dim), int(self.depth.feature_dim)

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def features(self, rgb: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(fc7_RGB, fc7_D)."""
        return self.rgb(rgb), self.depth(depth)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        f_rgb, f_d = self.features(rgb, depth)
        return self.fusion(torch.cat([f_rgb, f_d], dim=1))


def build_model(
    arch: Arch,
    classes: list[str],
    *,
    input_size: int | None = None,
    depth_pretrain_classes: int = 40,
    init_weights: bool = True,
) -> TwoStreamNet:
    """A two-stream net with Xavier-initialised weights.

    `input_size` defaults to 224 (paper) / 64 (lite); the lite streams end in a global pool and take any size.
    `init_weights=False` skips Xavier init (use under `torch.device("meta")` before loading a state_dict).
    """
    if arch not in ("paper", "lite"):
        raise ValueError(f"arch: expected 'paper' or 'lite', got {arch!r}")
    size = input_size or (PAPER_INPUT_SIZE if arch == "paper" else LITE_INPUT_SIZE)
    if size < 32:
        raise ValueError(f"input_size: must be at least 32 pixels, got {size}")
    if not init_weights:
        return _construct(arch, classes, size, depth_pretrain_classes)
    # construct without torch's default init (the 330M-parameter paper nets would be initialised twice)
    with torch.device("meta"):
        model = _construct(arch, classes, size, depth_pretrain_classes)
    model = model.to_empty(device="cpu")
    xavier_init(model)
    return model


def _construct(arch: Arch, classes: list[str], size: int, depth_pretrain_classes: int) -> TwoStreamNet:
    if arch == "paper":
        rgb: nn.Module = VGG16RGBNet()
        depth: nn.Module = DepthNet(num_classes=depth_pretrain_classes, input_size=size)
    else:
        rgb = LiteRGBNet()
        depth = LiteDepthNet(num_classes=depth_pretrain_classes)
    rgb.input_size = depth.input_size = size
    return TwoStreamNet(arch, classes, rgb, depth, size)
