"""The optimiser step every training loop of the trainer takes (pretraining, self-supervision, fine-tuning)."""

from __future__ import annotations

from collections.abc import Callable

import torch

ProgressFn = Callable[[str, int, int, float], None]  # (stage, iteration done, iterations of stage, loss)


class Steps:
    """The iterations of one stage with one optimiser: each `step` zeroes the gradients, back-propagates,
    steps the optimiser (and the learning-rate schedule, if any), appends the loss to `losses` and reports
    progress."""

    def __init__(
        self,
        stage: str,
        total: int,
        opt: torch.optim.Optimizer,
        progress: ProgressFn | None = None,
        sched: torch.optim.lr_scheduler.LRScheduler | None = None,
        losses: list[float] | None = None,
    ):
        self.stage, self.total, self.opt, self.progress, self.sched = stage, total, opt, progress, sched
        self.losses: list[float] = [] if losses is None else losses

    def step(self, it: int, loss: torch.Tensor) -> float:
        """Iteration `it` (0-based) with its loss; returns the loss as a float."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        if self.sched is not None:
            self.sched.step()
        value = float(loss.detach())
        self.losses.append(value)
        if self.progress is not None:
            self.progress(self.stage, it + 1, self.total, value)
        return value
