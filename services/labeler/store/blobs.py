"""Content-addressed blob files (``blobs/<first 2 hex>/<sha256>``): written atomically (tmp + rename) and,
under durability ``"full"``, made durable before the row that references them commits (`BlobStore.put_many`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import sys
import uuid
from collections.abc import Iterable
from pathlib import Path

from services.labeler.store.base import Durability, LabelerError


def _load_syncfs():
    """libc's syncfs(2) (Linux): flush one file system's dirty data and metadata in one call."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).syncfs
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_SYNCFS = _load_syncfs() if sys.platform.startswith("linux") else None


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class BlobStore:
    """Content-addressed files: ``blobs/<first 2 hex>/<sha256>``; written atomically (tmp + rename)."""

    def __init__(self, root: Path, durability: Durability = "full"):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.durability = durability

    def path(self, digest: str) -> Path:
        if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
            raise LabelerError(f"blob: {digest!r} is not a sha256 hex digest")
        return self.root / digest[:2] / digest

    def put_many(self, blobs: Iterable[bytes]) -> list[str]:
        """Write blobs that are not there yet; durable (per the policy) when this returns.

        ``full``: every file is written under a temporary name, made durable, then renamed into place and the
        renames made durable, so a final name only ever holds complete data (a later ingest that finds the
        name trusts it). On Linux both steps are one ``syncfs`` each for the whole batch (~20x cheaper than
        an fsync per file); elsewhere an fsync per file and per folder."""
        digests: list[str] = []
        staged: list[tuple[Path, Path]] = []
        seen: set[str] = set()
        for data in blobs:
            d = hashlib.sha256(data).hexdigest()
            digests.append(d)
            p = self.path(d)
            if d in seen or p.exists():
                continue
            seen.add(d)
            p.parent.mkdir(exist_ok=True)
            tmp = p.parent / f".{d}.{uuid.uuid4().hex[:8]}.tmp"
            with open(tmp, "wb") as f:
                f.write(data)
                if self.durability == "full" and _SYNCFS is None:
                    f.flush()
                    os.fsync(f.fileno())
            staged.append((tmp, p))
        if not staged:
            return digests
        full = self.durability == "full"
        if full and _SYNCFS is not None:
            self._syncfs()  # the data, before any final name points at it
        for tmp, p in staged:
            os.replace(tmp, p)
        if full:
            if _SYNCFS is not None:
                self._syncfs()  # the renames
            else:
                for folder in {p.parent for _, p in staged}:
                    _fsync_dir(folder)
                _fsync_dir(self.root)
        return digests

    def _syncfs(self) -> None:
        fd = os.open(self.root, os.O_RDONLY)
        try:
            if _SYNCFS(fd) != 0:
                raise OSError(ctypes.get_errno(), f"syncfs({self.root}) failed")
        finally:
            os.close(fd)

    def get(self, digest: str) -> bytes:
        p = self.path(digest)
        try:
            return p.read_bytes()
        except FileNotFoundError:
            raise LabelerError(f"blob {digest}: missing from {self.root}") from None
