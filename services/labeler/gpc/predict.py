"""Streaming prediction for the labeler's GPCs: sequential chunks of test rows, optionally in parallel workers.

Each chunk's test-train squared distances (float32 matmuls, the cost at 163K x 8192) are computed once per
feature block and shared by every task. With ``workers`` > 1 consecutive chunks are computed by that many Python
threads, each with one torch thread and its own reused buffers: single-threaded GEMMs lose little per core,
and unlike two OpenMP threads on one chunk they never wait for each other at a barrier, which on a shared
machine (a descheduled thread) stretched a propagation by ~2x. Results are yielded in row order.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from .chunks import as_tensor, read_ahead, release_pages, torch_threads
from .ep import LowerTriangularRight, predict_latent


class ChunkPredictor:
    """The fitted factors in the working dtype, and the per-chunk computation (Algorithm 3.6)."""

    def __init__(self, gpc, dtype: torch.dtype):
        self.kernel, self.likelihood, self.device, self.dtype = gpc.kernel, gpc.likelihood, gpc.device, dtype
        log_alpha, log_beta = self.kernel.split(gpc.theta)
        self.neg_inv_2b2 = (-0.5 * torch.exp(-2.0 * log_beta)).to(dtype)[:, :, None, None]  # (T, B, 1, 1)
        self.log_amp = (2.0 * log_alpha.sum(-1)).to(dtype)[:, None, None]  # (T, 1, 1)
        self.b, self.kss = gpc._b.to(dtype), gpc._kss.to(dtype)
        self.tri = LowerTriangularRight(gpc._W.to(dtype))  # split once, reused by every chunk
        self.xtr_t = [x.to(dtype).T.contiguous() for x in gpc._xtrain_blocks]
        self.xtr_sqn = [x.square().sum(0, keepdim=True) for x in self.xtr_t]  # (1, n), in the working dtype
        self.n, self.T = gpc._X32.shape[0], gpc.num_tasks

    def buffers(self, rows: int, dim: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # reused by every chunk of one worker: fresh 100 MB temporaries per chunk cost page faults
        kw = {"dtype": self.dtype, "device": self.device}
        return (
            torch.empty(rows, dim, **kw),
            torch.empty(rows, self.n, **kw),
            torch.empty(self.T, rows, self.n, **kw),
        )

    def chunk(self, X: np.ndarray, i: int, j: int, bufs, ahead: int):
        """(mean, var, (i, j, p)) for rows [i, j), numpy (m, T); asks the kernel for rows ``ahead`` further on."""
        xbuf, dbuf, kbuf = bufs
        m, n = j - i, self.n
        xc = xbuf[:m]
        # torch converts float16 into the reused buffer ~10x faster than numpy into a fresh array
        xc.copy_(as_tensor(X[i:j]))
        release_pages(X, i, j)
        read_ahead(X, i + ahead, j + ahead)  # this buffer's next chunk: its reads overlap the matmuls
        log_k = kbuf[:, :m].copy_(self.log_amp.expand(-1, m, n))
        d = dbuf[:m]
        for blk, part in enumerate(self.kernel.parts):
            xb = part.block(xc)
            torch.mm(xb, self.xtr_t[blk], out=d)
            d.mul_(-2.0).add_(self.xtr_sqn[blk]).add_(torch.linalg.vector_norm(xb, dim=-1).square_()[:, None])
            log_k.addcmul_(self.neg_inv_2b2[:, blk], d.clamp_min_(0.0))
        Ks = log_k.exp_()
        mean, var = predict_latent(Ks, self.kss[:, None].expand(-1, m), self.b, self.tri)
        p = self.likelihood.predict(mean, var)
        return mean.T.cpu().numpy(), var.T.cpu().numpy(), (i, j, p.T.float().cpu().numpy())

    def stream(self, X: np.ndarray, chunk: int, workers: int = 1) -> Iterator[tuple]:
        """chunk() for every chunk of X in order, ``workers`` chunks in flight (one torch thread each if > 1)."""
        N = X.shape[0]
        ranges = [(i, min(i + chunk, N)) for i in range(0, N, chunk)]
        workers = max(1, min(int(workers), len(ranges)))
        bufs = [self.buffers(min(chunk, N), X.shape[1]) for _ in range(workers)]
        ahead = chunk * workers
        read_ahead(X, 0, ahead)
        if workers == 1:
            for i, j in ranges:
                yield self.chunk(X, i, j, bufs[0], ahead)
            return
        with (
            torch_threads(1),
            ThreadPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,)) as pool,
        ):
            todo = iter(enumerate(ranges))
            pending: deque = deque()

            def submit() -> None:
                nxt = next(todo, None)
                if nxt is None:
                    return
                k, (i, j) = nxt  # chunk k uses buffer set k % workers, free once chunk k - workers is done
                pending.append(pool.submit(self.chunk, X, i, j, bufs[k % workers], ahead))

            for _ in range(workers):
                submit()
            while pending:
                res = pending.popleft().result()
                submit()
                yield res
