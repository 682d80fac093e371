"""Weaksight recognizer checkpoints, and import of an ImageNet VGG16 state_dict (torchvision key layout).

A checkpoint is one `torch.save`d dict of plain types (loadable with ``weights_only=True``)::

    {"format": "weaksight-recognizer/1", "arch": "paper"|"lite", "classes": [...], "input_size": int,
     "meta": {"version", "rgb_init", "created", "parent", "job_id", ...}, "state_dict": {...}}

ImageNet VGG16 for the RGB-Net: a user who has torchvision's ``vgg16-397923af.pth`` (or any state_dict with its
keys: ``features.0.weight`` ... ``features.28.bias``, ``classifier.0`` = fc6, ``classifier.3`` = fc7,
``classifier.6`` = the 1000-way ImageNet layer, which is dropped) imports it with::

    model = build_model("paper", classes)
    import_torchvision_vgg16(model, torch.load("vgg16-397923af.pth", weights_only=True))

or sets ``imagenet_vgg16_path`` in the recognizer / trainer config. torchvision itself is not needed.
"""

from __future__ import annotations

import hashlib
import io
import time
from pathlib import Path
from typing import Any, BinaryIO

import torch

from common.model.nets import TwoStreamNet, VGG16RGBNet, build_model

FORMAT = "weaksight-recognizer/1"
VGG16_CONV_INDICES = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)  # torchvision features.N of each conv
TORCHVISION_FC = {"classifier.0": "fc6", "classifier.3": "fc7"}  # classifier.6 (ImageNet fc8) is dropped


class CheckpointError(ValueError):
    """A checkpoint file or state_dict that cannot be used, with the reason."""


def checkpoint_dict(model: TwoStreamNet, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    meta = dict(meta or {})
    meta.setdefault("created", time.time())
    return {
        "format": FORMAT,
        "arch": model.arch,
        "classes": list(model.classes),
        "input_size": int(model.input_size),
        "meta": meta,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }


def save_checkpoint(
    model: TwoStreamNet, path: str | Path | BinaryIO, meta: dict[str, Any] | None = None
) -> None:
    """Write `model` with its class list, arch, input size and `meta` (version, rgb_init, parent, ...)."""
    if isinstance(path, str | Path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint_dict(model, meta), path)


def checkpoint_to_bytes(model: TwoStreamNet, meta: dict[str, Any] | None = None) -> bytes:
    buf = io.BytesIO()
    save_checkpoint(model, buf, meta)
    return buf.getvalue()


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def load_checkpoint(
    path: str | Path | bytes | BinaryIO, map_location: str | torch.device = "cpu"
) -> tuple[TwoStreamNet, dict[str, Any]]:
    """Read a weaksight checkpoint -> (model in eval mode, meta incl. arch / classes / input_size)."""
    src: Any = io.BytesIO(path) if isinstance(path, bytes | bytearray | memoryview) else path
    try:
        ckpt = torch.load(src, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for corrupt / foreign files
        raise CheckpointError(f"checkpoint: cannot read {_name(path)}: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        fmt = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"checkpoint.format: expected {FORMAT!r}, got {fmt!r} in {_name(path)}")
    for key in ("arch", "classes", "input_size", "state_dict"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint.{key}: missing in {_name(path)}")
    state = ckpt["state_dict"]
    depth_classes = int(state["depth.fc8.weight"].shape[0]) if "depth.fc8.weight" in state else 40
    # build on the meta device (no init, no memory), then adopt the stored tensors
    with torch.device("meta"):
        model = build_model(
            ckpt["arch"],
            list(ckpt["classes"]),
            input_size=int(ckpt["input_size"]),
            depth_pretrain_classes=depth_classes,
            init_weights=False,
        )
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint.state_dict: does not fit arch {ckpt['arch']!r}: {e}") from e
    model.eval()
    meta = dict(ckpt.get("meta") or {})
    meta.update(arch=model.arch, classes=list(model.classes), input_size=model.input_size)
    return model, meta


def _name(path: Any) -> str:
    return str(path) if isinstance(path, str | Path) else f"<{type(path).__name__}>"


def import_torchvision_vgg16(
    model_or_rgbnet: TwoStreamNet | VGG16RGBNet, state_dict: dict[str, torch.Tensor] | str | Path
) -> dict[str, Any]:
    """Copy an ImageNet VGG16 (torchvision keys) into the RGB-Net: 13 convs, fc6, fc7; the 1000-way fc8 is dropped.

    Returns {"loaded": [our keys], "ignored": [their keys]}. Raises CheckpointError naming the first key whose
    shape does not match, or when no conv weights are found (a state_dict of another layout).
    """
    net = model_or_rgbnet.rgb if isinstance(model_or_rgbnet, TwoStreamNet) else model_or_rgbnet
    if not isinstance(net, VGG16RGBNet):
        raise CheckpointError(f"model: VGG16 weights fit only the paper RGB-Net, got {type(net).__name__}")
    if isinstance(state_dict, str | Path):
        state_dict = torch.load(state_dict, map_location="cpu", weights_only=True)
    sd = {k.removeprefix("module."): v for k, v in state_dict.items()}
    ours = net.state_dict()
    mapped: dict[str, torch.Tensor] = {}
    ignored: list[str] = []
    for key, value in sd.items():
        layer, _, param = key.rpartition(".")
        if layer.startswith("features."):
            target = key
        elif layer in TORCHVISION_FC:
            target = f"{TORCHVISION_FC[layer]}.{param}"
        else:
            ignored.append(key)
            continue
        if target not in ours:
            raise CheckpointError(
                f"state_dict[{key!r}]: no such VGG16 layer (expected convs at features.{VGG16_CONV_INDICES})"
            )
        if tuple(value.shape) != tuple(ours[target].shape):
            raise CheckpointError(
                f"state_dict[{key!r}]: shape {tuple(value.shape)} does not match VGG16's {tuple(ours[target].shape)}"
            )
        mapped[target] = value
    if not any(k.startswith("features.") for k in mapped):
        raise CheckpointError("state_dict: no 'features.N.weight' keys; not a torchvision VGG16 layout")
    with torch.no_grad():
        for target, value in mapped.items():
            ours[target].copy_(value.to(ours[target].dtype))
    return {"loaded": sorted(mapped), "ignored": sorted(ignored)}
