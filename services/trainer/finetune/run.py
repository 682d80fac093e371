"""The fine-tuning run: the three steps in order, with resumable checkpoints (see the package docstring)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from services.trainer.finetune.batchnorm import recalibrate_batchnorm
from services.trainer.finetune.config import FinetuneConfig, TrainError
from services.trainer.finetune.data import CropData, batch_indices, to_tensors
from services.trainer.finetune.loss import StepLoss, set_trainable, step_modules
from services.trainer.steps import ProgressFn, Steps


@dataclass
class FinetuneResult:
    losses: dict[str, list[float]]
    metrics: dict[str, float]
    resumed_from: tuple[str, int] | None
    seconds: float
    samples_seen: int


def _torch_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def _atomic_torch_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Finetuner:
    """Runs the three steps on a model, checkpointing to `checkpoint` so that a killed run resumes exactly.

    `rank`/`world` shard each mini-batch across DDP processes (every rank draws the same global batch and
    takes its slice); `wrap` turns the step's loss module into its DDP wrapper.
    """

    def __init__(
        self,
        model: nn.Module,
        data: CropData,
        cfg: FinetuneConfig,
        checkpoint: Path | None = None,
        run_id: str = "",
        progress: ProgressFn | None = None,
        rank: int = 0,
        world: int = 1,
        wrap: Callable[[nn.Module], nn.Module] | None = None,
    ):
        if len(data) == 0:
            raise TrainError("data: no training samples")
        self.model, self.data, self.cfg = model, data, cfg
        self.checkpoint = Path(checkpoint) if checkpoint else None
        self.run_id, self.progress = run_id, progress
        self.rank, self.world, self.wrap = rank, world, wrap
        self.device = next(model.parameters()).device  # the caller moves the model (cuda for the gpu preset)
        for s in cfg.steps:
            if s.batch_size % world:
                raise TrainError(
                    f"step {s.name}.batch_size: {s.batch_size} is not divisible by world size {world}"
                )

    def _state(self, step_i: int, it: int, opt: torch.optim.Optimizer, losses: dict) -> dict:
        return {
            "run_id": self.run_id,
            "fingerprint": self.cfg.fingerprint(),
            "step_index": step_i,
            "iteration": it,
            "model": self.model.state_dict(),
            "optimizer": opt.state_dict(),
            "losses": losses,
        }

    def _load(self) -> dict | None:
        if self.checkpoint is None or not self.checkpoint.exists():
            return None
        st = torch.load(self.checkpoint, map_location=self.device, weights_only=False)
        if st.get("run_id") != self.run_id or st.get("fingerprint") != self.cfg.fingerprint():
            return None  # a checkpoint of another job or config: start afresh
        return st

    def run(self, stop_after: int | None = None) -> FinetuneResult:
        """Train; `stop_after` (total iterations, for tests) stops early after checkpointing."""
        t0 = time.perf_counter()
        losses: dict[str, list[float]] = {s.name: [] for s in self.cfg.steps}
        st = self._load()
        start_step, start_it = 0, 0
        resumed = None
        if st is not None:
            self.model.load_state_dict(st["model"])
            start_step, start_it, losses = st["step_index"], st["iteration"], st["losses"]
            resumed = (
                self.cfg.steps[start_step].name if start_step < len(self.cfg.steps) else "done",
                start_it,
            )
        n = len(self.data)
        done_total = sum(s.iterations for s in self.cfg.steps[:start_step]) + start_it
        with ThreadPoolExecutor(1, thread_name_prefix="finetune-batches") as prefetch:
            done = self._steps(prefetch, st, start_step, start_it, losses, n, done_total, stop_after)
        self.model.eval()
        return FinetuneResult(losses, {}, resumed, time.perf_counter() - t0, done)

    def _batch(self, step_i: int, local_b: int, it: int) -> tuple[np.ndarray, tuple]:
        """(indices, tensors) of one rank's share of a mini-batch: a pure function of (seed, step, it)."""
        sc = self.cfg.steps[step_i]
        idx = batch_indices(len(self.data), sc.batch_size, self.cfg.seed, step_i, it)
        idx = idx[self.rank * local_b : (self.rank + 1) * local_b]
        rng = np.random.default_rng([self.cfg.seed, step_i, it, self.rank, 1])
        return idx, to_tensors(self.data, idx, self.model.input_size, rng, self.cfg.augment)

    def _steps(
        self,
        prefetch: ThreadPoolExecutor,
        st: dict | None,
        start_step: int,
        start_it: int,
        losses: dict[str, list[float]],
        n: int,
        done_total: int,
        stop_after: int | None,
    ) -> int:
        """The steps from (start_step, start_it) on; returns the samples seen."""
        seen = 0
        for step_i in range(start_step, len(self.cfg.steps)):
            sc = self.cfg.steps[step_i]
            params = set_trainable(self.model, sc.name)
            opt = torch.optim.SGD(params, lr=sc.lr, momentum=sc.momentum, weight_decay=sc.weight_decay)
            it0 = 0
            if st is not None and step_i == start_step and start_it > 0:
                opt.load_state_dict(st["optimizer"])
                it0 = start_it
            loss_mod: nn.Module = StepLoss(self.model, sc.name)
            if self.wrap is not None:
                loss_mod = self.wrap(loss_mod)
            local_b = sc.batch_size // self.world
            steps = Steps(sc.name, sc.iterations, opt, self.progress, losses=losses[sc.name])

            # the next mini-batch is drawn, augmented and prepared in a thread while this one trains (OpenCV
            # and NumPy release the GIL): a pure function of (seed, step, iteration), so nothing changes
            pending = prefetch.submit(self._batch, step_i, local_b, it0) if it0 < sc.iterations else None
            for it in range(it0, sc.iterations):
                idx, tensors = pending.result()
                pending = (
                    prefetch.submit(self._batch, step_i, local_b, it + 1) if it + 1 < sc.iterations else None
                )
                torch.manual_seed(_torch_seed(self.cfg.seed, step_i, it, self.rank))
                rgb, d, y, w = (t.to(self.device, non_blocking=True) for t in tensors)
                steps.step(it, loss_mod(rgb, d, y, w))
                seen += len(idx)
                done_total += 1
                last = it + 1 == sc.iterations
                if last:
                    recalibrate_batchnorm(
                        self.model,
                        self.data,
                        step_modules(self.model, sc.name),
                        sc.batch_size,
                        self.cfg.bn_recalibration_batches,
                    )
                if (
                    self.checkpoint is not None
                    and self.rank == 0
                    and ((it + 1) % self.cfg.checkpoint_every == 0 or last)
                ):
                    nxt = (step_i + 1, 0) if last else (step_i, it + 1)
                    _atomic_torch_save(self._state(nxt[0], nxt[1], opt, losses), self.checkpoint)
                if stop_after is not None and done_total >= stop_after:
                    if pending is not None:
                        pending.cancel()
                    return seen
        return seen
