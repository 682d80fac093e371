"""Crops -> network input tensors.

RGB: resized (area averaging when shrinking), scaled to [0, 1], normalised with ImageNet mean / std (the
RGB-Net's pretraining statistics). Depth: fed raw and metric as the paper (no colour mapping): converted to
metres, resized with only valid readings averaged, then normalised per crop by subtracting the median valid
depth and dividing by a fixed metric scale, so that shape stays metric while the distance to the camera drops
out. Pixels without a reading (0, including everything outside the proposal mask) become 0.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEPTH_SCALE_M = 0.1  # metres of relative depth that map to 1.0 at the network input
DEPTH_CLIP = 5.0  # |relative depth| / DEPTH_SCALE_M is clipped here (stray far / near readings)
VALID_WEIGHT_MIN = 0.5  # a resized depth pixel counts as a reading when at least half its area had one


def check_crops(rgb_crops: np.ndarray, depth_crops: np.ndarray) -> None:
    """Raise ValueError naming the field when the crop arrays do not have the contract's shapes and dtypes."""
    if not isinstance(rgb_crops, np.ndarray) or rgb_crops.dtype != np.uint8:
        raise ValueError(
            f"rgb_crops: expected a uint8 array, got {getattr(rgb_crops, 'dtype', type(rgb_crops))}"
        )
    if not isinstance(depth_crops, np.ndarray) or depth_crops.dtype != np.uint16:
        raise ValueError(
            f"depth_crops: expected a uint16 array, got {getattr(depth_crops, 'dtype', type(depth_crops))}"
        )
    if rgb_crops.ndim != 4 or rgb_crops.shape[3] != 3 or rgb_crops.shape[1] != rgb_crops.shape[2]:
        raise ValueError(f"rgb_crops: expected shape (B, S, S, 3), got {rgb_crops.shape}")
    if depth_crops.shape != rgb_crops.shape[:3]:
        raise ValueError(
            f"depth_crops: expected shape {rgb_crops.shape[:3]} to match rgb_crops, got {depth_crops.shape}"
        )
    if rgb_crops.shape[1] == 0:
        raise ValueError(f"rgb_crops: zero-size crops, shape {rgb_crops.shape}")


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] == size and x.shape[-2] == size:
        return x
    if x.shape[-1] > size:
        return F.interpolate(x, size=(size, size), mode="area")
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)


def prepare_rgb(rgb_crops: np.ndarray, input_size: int) -> torch.Tensor:
    """(B, S, S, 3) uint8 -> (B, 3, n, n) float32, ImageNet-normalised."""
    x = (
        torch.from_numpy(np.require(rgb_crops, requirements=["C", "W"]))
        .permute(0, 3, 1, 2)
        .float()
        .div_(255.0)
    )
    x = _resize(x, input_size)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


def prepare_depth(depth_crops: np.ndarray, depth_scale: float, input_size: int) -> torch.Tensor:
    """(B, S, S) uint16 in depth_scale units -> (B, 1, n, n) float32, per-crop median-centred metric depth."""
    if not (depth_scale > 0 and np.isfinite(depth_scale)):
        raise ValueError(f"depth_scale: must be a positive number of metres per unit, got {depth_scale}")
    d = torch.from_numpy(depth_crops.astype(np.float32)).unsqueeze(1) * float(depth_scale)  # metres
    valid = (d > 0).float()
    if d.shape[-1] != input_size:
        # average only valid readings: resize depth*valid and valid, divide
        dv, w = _resize(d * valid, input_size), _resize(valid, input_size)
        valid = (w >= VALID_WEIGHT_MIN).float()
        d = torch.where(valid > 0, dv / w.clamp_min(1e-6), torch.zeros_like(dv))
    b = d.shape[0]
    flat, vflat = d.view(b, -1), valid.view(b, -1) > 0
    # per-crop median of valid readings (NaN-median ignores the holes); crops with no reading stay all zero
    med = torch.where(vflat, flat, torch.full_like(flat, float("nan"))).nanmedian(dim=1).values
    med = torch.nan_to_num(med, nan=0.0).view(b, 1, 1, 1)
    out = ((d - med) / DEPTH_SCALE_M).clamp_(-DEPTH_CLIP, DEPTH_CLIP) * valid
    return out.contiguous()


def prepare_batch(
    rgb_crops: np.ndarray, depth_crops: np.ndarray, depth_scale: float, input_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, S, S, 3) uint8 + (B, S, S) uint16 -> rgb (B, 3, n, n) float32, depth (B, 1, n, n) float32."""
    check_crops(rgb_crops, depth_crops)
    if input_size <= 0:
        raise ValueError(f"input_size: must be positive, got {input_size}")
    return prepare_rgb(rgb_crops, input_size), prepare_depth(depth_crops, depth_scale, input_size)
