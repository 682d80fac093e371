"""Kernels for the labeler's GPC: an RBF per feature block and their product.

The paper's kernel is k(x, x') = k_I(x_I, x_I') * k_D(x_D, x_D') over the [fc7_RGB, fc7_D] blocks, each an RBF
alpha^2 exp(-||x - x'||^2 / (2 beta^2)). Hyper-parameters live in log space, laid out per task (category) as
``theta[c] = [log alpha_1, ..., log alpha_B, log beta_1, ..., log beta_B]`` so that a batch of C one-vs-rest
problems is one (C, 2B) tensor.

Kernels are evaluated from precomputed squared distances: the distances do not depend on the hyper-parameters,
so ML-II computes them once and every kernel/gradient evaluation is elementwise work on (C, n, n) tensors.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def squared_distances(x1: torch.Tensor, x2: torch.Tensor | None = None) -> torch.Tensor:
    """||x1_i - x2_j||^2 as ||x||^2 + ||x'||^2 - 2 x.x' (one matmul), clamped at 0 against round-off."""
    sym = x2 is None
    x2 = x1 if sym else x2
    n1 = (x1 * x1).sum(-1)
    n2 = n1 if sym else (x2 * x2).sum(-1)
    d = n1[..., :, None] + n2[..., None, :] - 2.0 * (x1 @ x2.transpose(-1, -2))
    d = d.clamp_min_(0.0)
    if sym:
        d.diagonal(dim1=-2, dim2=-1).zero_()
    return d


class RBF:
    """alpha^2 exp(-||x - x'||^2 / (2 beta^2)) on one feature block (columns ``start:stop``)."""

    def __init__(self, start: int, stop: int):
        if not 0 <= start < stop:
            raise ValueError(f"RBF block: need 0 <= start < stop, got start={start}, stop={stop}")
        self.start, self.stop = start, stop

    @property
    def dim(self) -> int:
        return self.stop - self.start

    def block(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., self.start : self.stop]

    def sqdist(self, x1: torch.Tensor, x2: torch.Tensor | None = None) -> torch.Tensor:
        return squared_distances(self.block(x1), None if x2 is None else self.block(x2))

    @staticmethod
    def log_k(log_alpha: torch.Tensor, log_beta: torch.Tensor, sqdist: torch.Tensor) -> torch.Tensor:
        """log k for a batch of hyper-parameters (C,) over distances (n1, n2) -> (C, n1, n2)."""
        inv_2b2 = 0.5 * torch.exp(-2.0 * log_beta)
        return 2.0 * log_alpha[:, None, None] - inv_2b2[:, None, None] * sqdist


class ProductRBF:
    """k(x, x') = prod_b RBF_b(x_b, x_b') over consecutive feature blocks of sizes ``block_dims``."""

    def __init__(self, block_dims: Sequence[int]):
        block_dims = tuple(int(d) for d in block_dims)
        if not block_dims or any(d <= 0 for d in block_dims):
            raise ValueError(f"block_dims: need one or more positive sizes, got {block_dims}")
        self.block_dims = block_dims
        edges = [0]
        for d in block_dims:
            edges.append(edges[-1] + d)
        self.parts = [RBF(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]

    @property
    def num_blocks(self) -> int:
        return len(self.parts)

    @property
    def num_params(self) -> int:
        return 2 * self.num_blocks

    @property
    def input_dim(self) -> int:
        return sum(self.block_dims)

    def split(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, 2B) -> log_alpha (C, B), log_beta (C, B)."""
        b = self.num_blocks
        return theta[:, :b], theta[:, b:]

    def sqdists(self, x1: torch.Tensor, x2: torch.Tensor | None = None) -> torch.Tensor:
        """Per-block squared distances, (B, n1, n2)."""
        return torch.stack([p.sqdist(x1, x2) for p in self.parts])

    def K(self, theta: torch.Tensor, sqdists: torch.Tensor) -> torch.Tensor:
        """Kernel matrices (C, n1, n2) for C hyper-parameter rows from per-block distances (B, n1, n2)."""
        log_alpha, log_beta = self.split(theta)
        log_k = sum(RBF.log_k(log_alpha[:, b], log_beta[:, b], sqdists[b]) for b in range(self.num_blocks))
        return torch.exp(log_k)

    def Kdiag(self, theta: torch.Tensor) -> torch.Tensor:
        """Prior variance k(x, x) = prod_b alpha_b^2, per task (C,)."""
        log_alpha, _ = self.split(theta)
        return torch.exp(2.0 * log_alpha.sum(-1))

    def grad_contract(
        self, theta: torch.Tensor, sqdists: torch.Tensor, K: torch.Tensor, A: torch.Tensor
    ) -> torch.Tensor:
        """sum_ij A_ij dK_ij/dtheta_p for every task and hyper-parameter, (C, 2B).

        dK/dlog alpha_b = 2 K and dK/dlog beta_b = K * D_b / beta_b^2, so only elementwise products are needed.
        """
        _, log_beta = self.split(theta)
        AK = A * K
        s = AK.sum((-1, -2))
        g_alpha = (2.0 * s)[:, None].expand(-1, self.num_blocks)
        g_beta = torch.stack(
            [
                (AK * sqdists[b]).sum((-1, -2)) * torch.exp(-2.0 * log_beta[:, b])
                for b in range(self.num_blocks)
            ],
            dim=-1,
        )
        return torch.cat([g_alpha, g_beta], dim=-1)
