"""BatchNorm recalibration after a step ("precise BN"): see recalibrate_batchnorm."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from services.trainer.finetune.data import CropData, to_tensors


@torch.no_grad()
def recalibrate_batchnorm(
    model: nn.Module, data: CropData, modules: list[nn.Module], batch_size: int, max_batches: int
) -> int:
    """Re-estimate the BatchNorm statistics of the trained modules on un-augmented training crops.

    Running averages lag behind weights that moved fast (lr 1e-2, a few hundred iterations), and the eval-mode
    net is then much worse than the train-mode one; a cumulative pass over the data fixes that ("precise BN").
    Every DDP rank uses the same (full) data, so the buffers stay identical across ranks. Returns #BN layers.
    """
    bns = [m for mod in modules for m in mod.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns or max_batches < 1:
        return 0
    was = model.training
    model.eval()
    saved = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average over the passes below
        bn.train()
    # a stream's BN statistics depend on that stream's input only: run just the streams that hold the layers
    # (the depth step's recalibration needs no RGB pass); anything else with BN gets the whole forward
    ids = {id(bn) for bn in bns}
    streams = [getattr(model, n, None) for n in ("rgb", "depth")]
    held = [any(id(m) in ids for m in s.modules()) if s is not None else False for s in streams]
    inside = {id(m) for s, h in zip(streams, held, strict=True) if h for m in s.modules()}
    whole = any(i not in inside for i in ids)
    n = len(data)
    dev = next(model.parameters()).device
    for b in range(min(max_batches, -(-n // batch_size))):
        idx = np.arange(b * batch_size, min((b + 1) * batch_size, n))
        rgb, d, _, _ = to_tensors(data, idx, model.input_size, None, None)
        if whole:
            model(rgb.to(dev), d.to(dev))
            continue
        if held[0]:
            model.rgb(rgb.to(dev))
        if held[1]:
            model.depth(d.to(dev))
    for bn, mom in zip(bns, saved, strict=True):
        bn.momentum = mom
    model.train(was)
    return len(bns)
