"""The EP posterior's LAPACK calls on the CPU through scipy's (OpenBLAS) LAPACK: Cholesky, triangular inverse.

EP needs, every sweep, the diagonal of Sigma = K - K S^1/2 B^-1 S^1/2 K. Since S^1/2 Sigma S^1/2 = I - B^-1
exactly, tau_i var_i = 1 - (B^-1)_ii, and diag(B^-1) is the column norms of L^-1: a Cholesky (n^3/3) and a
triangular inverse (n^3/3), where the textbook V = L^-1 S^1/2 K is a full triangular solve (n^3). torch has no
triangular inverse (``solve_triangular(L, I)`` and ``cholesky_inverse`` cost a full n^3 in MKL), so these two
come from scipy. Measured on the bench machine (AMD EPYC, one thread, n = 524, thread CPU ms): torch potrf 1.8 +
trsm 4.7 against scipy potrf 1.45 + trtri 2.1; the gradient's B^-1 = L^-T L^-1 is then a ``lauum`` (1.4 ms)
instead of torch's ``cholesky_inverse`` (4.4 ms). The LAPACK wrappers release the GIL, so the fit's worker
threads run them in parallel; the fit holds OpenBLAS to one thread per call (``single_threaded_blas``).

Layout: a C-ordered torch matrix M is, seen by Fortran, M^T. B is symmetric, so its storage is handed to potrf
as is and, factored in place, holds L^T in C order: ``L = B.mT`` without a copy.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch

try:  # scipy is a dependency of the GPC (L-BFGS-B); its LAPACK is what this module needs
    from scipy.linalg import lapack as _lapack
except ImportError:  # pragma: no cover
    _lapack = None


def usable(K: torch.Tensor) -> bool:
    """True where these routines apply: a float64 CPU tensor, and scipy's LAPACK importable."""
    return _lapack is not None and K.device.type == "cpu" and K.dtype == torch.float64


def cholesky_and_inverse(B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """L and L^-1 (C, n, n) of a batch of SPD matrices; B (contiguous) is overwritten (it holds L^T after).

    Both are returned as transposed views of C-ordered storage (lower triangular, zeros above). None when a
    factorisation fails (the caller falls back to torch's Cholesky with jitter; B must then be rebuilt).
    """
    Linv_t = torch.empty_like(B)  # C order: (L^-1)^T
    for c in range(B.shape[0]):
        a = B[c].numpy().T  # Fortran view of B[c]^T = B[c]
        f, info = _lapack.dpotrf(a, lower=1, clean=1, overwrite_a=1)
        if info != 0:
            return None
        _into(a, f)
        g = Linv_t[c].numpy().T
        g[...] = f
        h, info = _lapack.dtrtri(g, lower=1, overwrite_c=1)
        if info != 0:
            return None
        _into(g, h)
    return B.mT, Linv_t.mT


def _into(view, result) -> None:
    """The wrapper works in place on a Fortran-contiguous float64 array; copy back where it did not."""
    if result is not view and not np.shares_memory(result, view):  # pragma: no cover
        view[...] = result


def inverse_from_inverse_factor(Linv: torch.Tensor) -> torch.Tensor:
    """B^-1 = L^-T L^-1 (C, n, n), symmetric, from L^-1 as returned by ``cholesky_and_inverse`` (lauum)."""
    out = torch.empty_like(Linv)
    for c in range(Linv.shape[0]):
        a = out[c].numpy().T  # Fortran view, filled with L^-1 (lower)
        a[...] = Linv[c].numpy()
        r, info = _lapack.dlauum(a, lower=1, overwrite_c=1)
        if info != 0:  # pragma: no cover - lauum of a triangular matrix does not fail
            raise RuntimeError(f"dlauum failed: info {info}")
        _into(a, r)
    # lauum wrote the lower triangle of L^-T L^-1 (Fortran), the upper one of ``out`` (C order): mirror it
    return out.triu() + out.triu(1).mT


@contextlib.contextmanager
def single_threaded_blas():
    """OpenBLAS at one thread per call while the block runs (threadpoolctl, when installed).

    The fit's worker threads each call LAPACK; an OpenBLAS call that uses its own thread pool serialises
    callers on the pool and, on two cores, doubles the threads. Process-wide for the block's duration.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield
