"""The paper's weakly-supervised loss, which modules each step trains, and the held-out evaluation.

Loss (the paper's weakly-supervised softmax loss), mean-normalised over the mini-batch::

    loss = ( sum_{i in manual} -log p(y_i | x_i)  +  eta * sum_{j in GP} -log p(y_j | x_j) ) / B

with B the mini-batch size (manual, import and GP samples together). Dividing by B rather than by the sum of
weights keeps eta's meaning exactly the paper's (a GP sample counts eta times a manual one, whatever the batch
mix) and keeps the learning rate independent of the batch size. `import` labels count as manual (weight 1).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.trainer.finetune.config import STEP_NAMES
from services.trainer.finetune.data import CropData, to_tensors


def weighted_nll(logits: torch.Tensor, targets: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_i w_i * -log softmax(logits_i)[y_i] / B  (w = 1 manual, eta GP; see the module docstring)."""
    nll = F.cross_entropy(logits, targets, reduction="none")
    return (weights * nll).sum() / logits.shape[0]


def step_modules(model: nn.Module, step: str) -> list[nn.Module]:
    """The modules a step trains; everything else is frozen."""
    if step == "depth":
        return [model.depth, model.depth_head]
    if step == "both":
        return [model.rgb, model.depth, model.rgb_head, model.depth_head]
    if step == "fusion":
        return [model.fusion]
    raise ValueError(f"step: {step!r} is not one of {STEP_NAMES}")


def set_trainable(model: nn.Module, step: str) -> list[nn.Parameter]:
    """Freeze all but the step's modules (requires_grad + eval mode); returns the trainable parameters."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    params: list[nn.Parameter] = []
    # the Depth-Net's own fc8 is its pretraining head (ModelNet classes): fine-tuning never uses it
    skip = {id(p) for p in getattr(model.depth, "fc8", nn.Identity()).parameters()}
    for m in step_modules(model, step):
        m.train()
        for p in m.parameters():
            if id(p) not in skip:
                p.requires_grad_(True)
                params.append(p)
    return params


class StepLoss(nn.Module):
    """The loss of one step as a module, so DDP can wrap exactly what is trained."""

    def __init__(self, model: nn.Module, step: str):
        super().__init__()
        self.model, self.step = model, step

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, y: torch.Tensor, w: torch.Tensor
    ) -> torch.Tensor:
        m = self.model
        if self.step == "depth":
            return weighted_nll(m.depth_head(m.depth(depth)), y, w)
        if self.step == "both":
            f_rgb, f_d = m.features(rgb, depth)
            return weighted_nll(m.rgb_head(f_rgb), y, w) + weighted_nll(m.depth_head(f_d), y, w)
        return weighted_nll(m(rgb, depth), y, w)


@torch.no_grad()
def evaluate(model: nn.Module, data: CropData, batch_size: int = 32) -> dict[str, float]:
    """Accuracy of the fused, RGB and depth heads and the (weighted) fused loss, no augmentation."""
    if len(data) == 0:
        return {}
    was = model.training
    dev = next(model.parameters()).device
    model.eval()
    correct = {"fused": 0, "rgb": 0, "depth": 0}
    loss = 0.0
    for start in range(0, len(data), batch_size):
        idx = np.arange(start, min(start + batch_size, len(data)))
        rgb, d, y, w = (t.to(dev) for t in to_tensors(data, idx, model.input_size, None, None))
        f_rgb, f_d = model.features(rgb, d)
        fused = model.fusion(torch.cat([f_rgb, f_d], dim=1))  # = model(rgb, d), without a second pass
        loss += float(weighted_nll(fused, y, w)) * len(idx)
        correct["fused"] += int((fused.argmax(1) == y).sum())
        correct["rgb"] += int((model.rgb_head(f_rgb).argmax(1) == y).sum())
        correct["depth"] += int((model.depth_head(f_d).argmax(1) == y).sum())
    model.train(was)
    n = len(data)
    return {
        "acc": correct["fused"] / n,
        "acc_rgb": correct["rgb"] / n,
        "acc_depth": correct["depth"] / n,
        "loss": loss / n,
    }
