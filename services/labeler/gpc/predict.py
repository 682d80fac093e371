"""Streaming prediction for the labeler's GPCs: sequential chunks of test rows, optionally in parallel workers.

Each chunk's test-train squared distances (float32 matmuls, the cost at 163K x 8192) are computed once per
feature block and shared by every task. With ``workers`` > 1 consecutive chunks are computed by that many Python
threads, each with one torch thread and its own reused buffers: single-threaded GEMMs lose little per core,
and unlike two OpenMP threads on one chunk they never wait for each other at a barrier, which on a shared
machine (a descheduled thread) stretched a propagation by ~2x. Results are yielded in row order.

Memory: the ``chunk`` rows in flight are split across the workers (each holds chunk / workers rows), and the
float16 rows are converted to the working dtype in panels of ``CONVERT_PANEL_ROWS``, the memmap pages of each
panel released as soon as it is converted: the float32 copy of a whole chunk (128 MiB per worker at 4096 x
8192) is never held, only the (B, rows, n) distances and the (T, rows, n) kernel.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from .chunks import as_tensor, read_ahead, release_free_heap, release_pages, torch_threads
from .ep import LowerTriangularRight, predict_latent

# float16 rows converted to the working dtype at a time: 16 MiB at 8192-d float32, still a full-speed GEMM
CONVERT_PANEL_ROWS = 512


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
        """One worker's reused buffers: a conversion panel, the per-block distances and the task kernels."""
        # reused by every chunk of one worker: fresh 100 MB temporaries per chunk cost page faults
        kw = {"dtype": self.dtype, "device": self.device}
        return (
            torch.empty(min(rows, CONVERT_PANEL_ROWS), dim, **kw),
            torch.empty(len(self.kernel.parts), rows, self.n, **kw),
            torch.empty(self.T, rows, self.n, **kw),
        )

    def chunk(self, X: np.ndarray, i: int, j: int, bufs, ahead: int):
        """(mean, var, (i, j, p)) for rows [i, j), numpy (m, T); asks the kernel for rows ``ahead`` further on."""
        xbuf, dbuf, kbuf = bufs
        m, n = j - i, self.n
        read_ahead(X, i + ahead, j + ahead)  # this buffer's next chunk: its reads overlap the matmuls
        for a in range(i, j, xbuf.shape[0]):
            b = min(a + xbuf.shape[0], j)
            xp = xbuf[: b - a]
            # torch converts float16 into the reused buffer ~10x faster than numpy into a fresh array
            xp.copy_(as_tensor(X[a:b]))
            release_pages(X, a, b)
            for blk, part in enumerate(self.kernel.parts):
                xb, d = part.block(xp), dbuf[blk, a - i : b - i]
                torch.mm(xb, self.xtr_t[blk], out=d)
                d.mul_(-2.0).add_(self.xtr_sqn[blk]).add_(
                    torch.linalg.vector_norm(xb, dim=-1).square_()[:, None]
                )
        log_k = kbuf[:, :m].copy_(self.log_amp.expand(-1, m, n))
        for blk in range(len(self.kernel.parts)):
            log_k.addcmul_(self.neg_inv_2b2[:, blk], dbuf[blk, :m].clamp_min_(0.0))
        Ks = log_k.exp_()
        mean, var = predict_latent(Ks, self.kss[:, None].expand(-1, m), self.b, self.tri)
        p = self.likelihood.predict(mean, var)
        return mean.T.cpu().numpy(), var.T.cpu().numpy(), (i, j, p.T.float().cpu().numpy())

    def stream(self, X: np.ndarray, chunk: int, workers: int = 1) -> Iterator[tuple]:
        """chunk() for every chunk of X in order, ``workers`` chunks in flight (one torch thread each if > 1)."""
        N = X.shape[0]
        workers = max(1, min(int(workers), N))
        # the chunk's rows shared out among the workers: the memory in flight does not grow with them
        rows = -(-chunk // workers)
        ranges = [(i, min(i + rows, N)) for i in range(0, N, rows)]
        workers = max(1, min(workers, len(ranges)))
        bufs = [self.buffers(min(rows, N), X.shape[1]) for _ in range(workers)]
        try:
            yield from self._run(X, ranges, bufs, rows * workers)
        finally:
            bufs.clear()  # the buffers go first: then the heap's free pages (workers' temporaries) go back
            release_free_heap()

    def _run(self, X: np.ndarray, ranges: list[tuple[int, int]], bufs: list, ahead: int) -> Iterator[tuple]:
        workers = len(bufs)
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
