"""Reading prediction inputs in sequential chunks: float16 memmaps larger than RAM, with the kernel's read-ahead.

Prediction reads every row once, in order, for all tasks at once. For an ``np.memmap`` the next chunk's pages
are requested with MADV_WILLNEED while the current chunk is computed (the disk or page-cache reads overlap
the matmuls instead of stalling the first touch), and the pages of finished chunks are dropped with
MADV_DONTNEED so resident memory stays at a few chunks (they stay in the page cache).

``release_free_heap`` hands the C heap's free pages back to the kernel after a fit or a propagation: glibc
keeps what the worker threads freed in their arenas (measured: ~0.35 GB after one paper-scale fit, ~0.65 GB
after two), which the next phase and the next fit then carried on top of their own peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import mmap
import sys
import warnings
from contextlib import contextmanager

import numpy as np
import torch


@contextmanager
def torch_threads(n: int | None):
    old = torch.get_num_threads()
    if n is not None and n != old:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


def as_tensor(a: np.ndarray) -> torch.Tensor:
    with warnings.catch_warnings():  # a read-only memmap slice: the tensor is only copied from
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(np.ascontiguousarray(a))


def _advise(X: np.ndarray, row_start: int, row_stop: int, advice: int) -> None:
    """madvise rows [row_start, row_stop) of a C-contiguous np.memmap; anything else is left alone."""
    mm = getattr(X, "_mmap", None)
    row_stop = min(row_stop, X.shape[0])
    if not isinstance(mm, mmap.mmap) or not X.flags.c_contiguous or row_stop <= row_start:
        return
    base = np.frombuffer(mm, dtype=np.uint8).ctypes.data
    start = X[row_start:].ctypes.data - base
    stop = start + (row_stop - row_start) * X.strides[0]
    start -= start % mmap.PAGESIZE
    try:
        mm.madvise(advice, start, stop - start)
    except (OSError, ValueError, AttributeError):
        pass


def release_pages(X: np.ndarray, row_start: int, row_stop: int) -> None:
    """Drop the resident pages of rows [row_start, row_stop) of a memmap (they stay in the page cache)."""
    _advise(X, row_start, row_stop, mmap.MADV_DONTNEED)


def read_ahead(X: np.ndarray, row_start: int, row_stop: int) -> None:
    """Ask the kernel to start reading rows [row_start, row_stop) of a memmap now (asynchronous)."""
    _advise(X, row_start, row_stop, getattr(mmap, "MADV_WILLNEED", 3))


def _malloc_trim():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return None


_MALLOC_TRIM = _malloc_trim()


def release_free_heap() -> bool:
    """Return the C heap's free pages (every malloc arena) to the kernel: glibc's malloc_trim(0).

    Cheap (a walk of the free lists and madvise), and only pages no allocation uses are given back, so the
    next phase's first allocations fault them in again. False where the C library has no malloc_trim.
    """
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(ctypes.c_size_t(0))
    return True


@contextmanager
def heap_released_after():
    """release_free_heap() when the block ends, however it ends."""
    try:
        yield
    finally:
        release_free_heap()
