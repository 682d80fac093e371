"""The consumer side of a subscription: what Zenoh's callback hands a sample to, and fair draining of several.

Zenoh runs every subscriber callback of a session on its own receive threads: one callback that waits stalls
every other key and every query of that link (a full reliable inbox once held the labeler's API unanswered
for 13 s and lost proposal sets when Zenoh closed the blocked link). So `push` never waits:

* `LatestInbox` (``Delivery.LATEST``): the newest ``depth`` samples; an overwritten one is counted
  ``dropped``.
* `NewestInbox` (``Delivery.NEWEST``): coalescing, the newest sample *per key and publisher* wins
  (announcements, status); a replaced one is counted ``coalesced``, not lost: the stream is a state, and the
  state is the newest. At most ``depth`` (key, publisher) slots are kept (the oldest slot's sample goes,
  counted ``dropped``).
* `FifoInbox` (``Delivery.RELIABLE``): every sample, in order. ``depth`` samples wait in memory; past that
  they go to a `DiskSpill` (append-only segment files, anonymous so a killed process leaves nothing behind)
  and come back in order, counted ``spilled``. Only when the spill is at its byte limit (or the disk fails)
  is a sample refused, counted ``overflow`` and logged: a loss that is always counted, never silent.

`FairScheduler` drains several inboxes round-robin, several samples per input per turn, and waits only
when every input is empty (a push wakes it at once), so a flood on one key cannot starve another.
"""

from __future__ import annotations

import logging
import os
import struct
import tempfile
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import msgpack

from common.limits import MAX_PUBLISHERS, MAX_SEQ_GAP

log = logging.getLogger("weaksight.bus")
# key, payload, attachment; a keep-newest payload may still be Zenoh's buffer (ZBytes, `to_bytes()`):
# the subscription copies it out when it is read (common/bus.py)
Item = tuple[str, Any, bytes | None]
_ATT = "ws1"  # attachment tag: [tag, publisher id, seq, sent_at]
_REC = struct.Struct("<III")  # key, payload, attachment lengths of one spilled sample
_NO_ATT = 0xFFFFFFFF
SPILL_SEGMENT_BYTES = 16 << 20  # a fully read segment file is closed (freed); the last one is truncated


def pack_attachment(pid: str, seq: int) -> bytes:
    return msgpack.packb([_ATT, pid, seq, time.time()])


def unpack_attachment(raw: bytes | None) -> tuple[str, int, float]:
    if not raw:
        return "", -1, 0.0
    try:
        tag, pid, seq, sent = msgpack.unpackb(raw)
        if tag == _ATT:
            return str(pid)[:64], int(seq), float(sent)  # ids are 12 hex chars; never keep more
    except Exception:
        pass
    return "", -1, 0.0


def _skip(parts: list[Any], n: int) -> list[Any]:
    """What is left of `parts` once `n` bytes of them are written (pwritev may write less than asked)."""
    while parts and n >= len(parts[0]):
        n -= len(parts[0])
        parts = parts[1:]
    if parts and n:
        parts = [memoryview(parts[0])[n:], *parts[1:]]
    return parts


class DiskSpill:
    """FIFO of samples on disk, bounded by `max_bytes` of file space. Not thread-safe: the inbox's lock
    guards it. Files are anonymous temporary files (`tempfile.TemporaryFile`), freed when closed or when
    the process dies; crash durability is the senders' job (common/outbox.py keeps proposal sets)."""

    def __init__(self, directory: Path | None, max_bytes: int, segment_bytes: int = SPILL_SEGMENT_BYTES):
        self.directory, self.max_bytes, self.segment_bytes = directory, max_bytes, segment_bytes
        self.segments: deque[list[Any]] = deque()  # [file, write offset, read offset]
        self.count = 0
        self.disk_bytes = 0  # file space in use (read parts of the last segment included)

    def put(self, item: Item) -> bool:
        key, payload, att = item
        kb = key.encode()
        parts = [_REC.pack(len(kb), len(payload), _NO_ATT if att is None else len(att)), kb, payload]
        if att:
            parts.append(att)
        size = sum(len(p) for p in parts)
        if self.disk_bytes + size > self.max_bytes:
            return False
        if not self.segments or self.segments[-1][1] >= self.segment_bytes:
            if self.directory is not None:
                self.directory.mkdir(parents=True, exist_ok=True)
            f = tempfile.TemporaryFile(prefix="weaksight-spill-", dir=self.directory)
            self.segments.append([f, 0, 0])
        seg = self.segments[-1]
        # gathered, not joined: a 540x960 frame joined first cost two more copies of 2.6 MB (and fresh pages)
        # in the thread that feeds the inbox, when it is already behind
        fd, off = seg[0].fileno(), seg[1]
        while parts:
            n = os.pwritev(fd, parts, off)
            off += n
            parts = _skip(parts, n)
        seg[1] = off
        self.disk_bytes += size
        self.count += 1
        return True

    def get(self) -> Item | None:
        if not self.count:
            return None
        seg = self.segments[0]
        fd, off = seg[0].fileno(), seg[2]
        nk, np_, na = _REC.unpack(os.pread(fd, _REC.size, off))
        body = os.pread(fd, nk + np_ + (0 if na == _NO_ATT else na), off + _REC.size)
        seg[2] = off + _REC.size + len(body)
        self.count -= 1
        if seg[2] >= seg[1]:  # segment read to its end
            if len(self.segments) > 1:
                self.segments.popleft()[0].close()
                self.disk_bytes -= seg[1]
            else:
                os.ftruncate(fd, 0)
                self.disk_bytes -= seg[1]
                seg[1] = seg[2] = 0
        att = None if na == _NO_ATT else body[nk + np_ :]
        return body[:nk].decode(), body[nk : nk + np_], att

    def close(self) -> None:
        while self.segments:
            self.segments.popleft()[0].close()
        self.count = self.disk_bytes = 0


class Inbox:
    """Base: a lock and condition, the stream's counters, sequence-gap counting, and wakers (events a
    `FairScheduler` waits on). `push` is called from Zenoh's threads (or a MemoryBus publisher) and never
    waits for the consumer."""

    def __init__(self, depth: int, stats: Any):
        self.depth, self.stats = max(1, depth), stats
        self.cond = threading.Condition()
        self.closed = False
        self.last_seq: dict[tuple[str, str], int] = {}  # (publisher id, key) -> last sequence
        self.wakers: list[threading.Event] = []

    # --- subclasses ---
    def _put(self, item: Item) -> None: ...

    def _take(self) -> Item | None: ...

    def pending(self) -> int: ...

    # --- shared ---
    def push(self, item: Item) -> None:
        pid, seq, _ = unpack_attachment(item[2])
        with self.cond:
            if self.closed:
                return
            # gaps are counted on arrival: a sample we overwrite is `dropped`, never also `lost`. Sequence
            # numbers run per publisher *and key*: one bus's publishers (a segmenter's one per camera) share
            # its id, so a wildcard subscription would otherwise see their counters interleave as gaps
            if pid:
                self.note_seq((pid, str(item[0])), seq)
            self._put(item)
            self.cond.notify_all()
            wakers = list(self.wakers)
        for ev in wakers:
            ev.set()

    def pop(self, timeout: float | None) -> Item | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self.cond:
            while not self.pending() and not self.closed:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self.cond.wait(left)
            return self._take() if self.pending() else None

    def note_seq(self, source: tuple[str, str], seq: int) -> None:
        # the attachment is the sender's word: a gap counts as lost only when it is plausible, and only so
        # many publishers are remembered (a sender inventing ids must not grow this map without bound)
        if seq < 0:
            return
        last = self.last_seq.pop(source, None)
        if last is not None and seq > last + 1:
            if seq - last - 1 <= MAX_SEQ_GAP:
                self.stats.lost += seq - last - 1
            else:
                self.stats.seq_jumps += 1
        elif len(self.last_seq) >= MAX_PUBLISHERS:
            self.last_seq.pop(next(iter(self.last_seq)))  # the least recently heard publisher
        self.last_seq[source] = seq

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()
            wakers = list(self.wakers)
        for ev in wakers:
            ev.set()


class LatestInbox(Inbox):
    def __init__(self, depth: int, stats: Any):
        super().__init__(depth, stats)
        self.items: deque[Item] = deque()

    def _put(self, item: Item) -> None:
        if len(self.items) >= self.depth:
            self.items.popleft()
            self.stats.dropped += 1
        self.items.append(item)

    def _take(self) -> Item | None:
        return self.items.popleft() if self.items else None

    def pending(self) -> int:
        return len(self.items)


class NewestInbox(Inbox):
    """Newest sample per key and publisher; slots are served oldest update first. Per publisher so that
    one sender's samples never replace another's before the consumer has screened them (a node checks
    every model announcement's signature: an untrusted sender must not hide the trainer's)."""

    def __init__(self, depth: int, stats: Any):
        super().__init__(depth, stats)
        self.items: OrderedDict[tuple[str, str], Item] = OrderedDict()

    def _put(self, item: Item) -> None:
        slot = (item[0], unpack_attachment(item[2])[0])
        if slot in self.items:
            del self.items[slot]
            self.stats.coalesced += 1
        elif len(self.items) >= self.depth:
            self.items.popitem(last=False)
            self.stats.dropped += 1
        self.items[slot] = item

    def _take(self) -> Item | None:
        return self.items.popitem(last=False)[1] if self.items else None

    def pending(self) -> int:
        return len(self.items)


class FifoInbox(Inbox):
    """Every sample in order: `depth` in memory, the rest in a disk spill. Memory samples are always older
    than spilled ones (once spilling starts, new samples go to disk until it is read empty)."""

    def __init__(
        self, depth: int, stats: Any, spill_dir: Path | None = None, spill_max_bytes: int = 256 << 20
    ):
        super().__init__(depth, stats)
        self.items: deque[Item] = deque()
        self.spill = DiskSpill(spill_dir, spill_max_bytes)
        self._warned = 0.0

    def _put(self, item: Item) -> None:
        if not self.spill.count and len(self.items) < self.depth:
            self.items.append(item)
            return
        try:
            ok = self.spill.put(item)
        except OSError as e:  # disk full or gone: the same counted refusal as the byte limit
            ok, self.stats.last_error = False, f"{item[0]}: spill failed: {e}"
        if ok:
            self.stats.spilled += 1
            return
        self.stats.overflow += 1
        now = time.monotonic()
        if now - self._warned > 5.0:  # counted every time, logged at most every 5 s
            self._warned = now
            log.warning(
                "%s: reliable inbox and its %d-byte spill are full: sample refused (%d so far)",
                item[0], self.spill.max_bytes, self.stats.overflow,
            )  # fmt: skip

    def _take(self) -> Item | None:
        if self.items:
            return self.items.popleft()
        return self.spill.get()

    def pending(self) -> int:
        return len(self.items) + self.spill.count

    def close(self) -> None:
        super().close()
        with self.cond:
            self.items.clear()
            self.spill.close()


class Source(Protocol):
    """What `FairScheduler` drains: a subscription (common.bus.Subscription) or anything with these."""

    def take(self, n: int) -> list[Any]: ...

    def add_waker(self, ev: threading.Event) -> None: ...

    def remove_waker(self, ev: threading.Event) -> None: ...


class FairScheduler:
    """Round-robin over several inputs: each turn takes up to ``per_turn[i]`` samples from each input that
    has any (the first input served moves on by one every turn), and blocks only when all are empty.
    ``wait`` is injectable so tests can drive it without sleeping."""

    def __init__(
        self,
        sources: Sequence[Source],
        per_turn: int | Sequence[int] = 16,
        wait: Callable[[threading.Event, float], Any] | None = None,
    ):
        self.sources = list(sources)
        n = len(self.sources)
        self.per_turn = [per_turn] * n if isinstance(per_turn, int) else list(per_turn)
        if len(self.per_turn) != n or min(self.per_turn, default=1) < 1:
            raise ValueError(f"per_turn: need one count >= 1 per input, got {per_turn!r}")
        self.ready = threading.Event()
        self._wait = wait or (lambda ev, t: ev.wait(t))
        self._start = 0
        self.turns = self.idle_waits = 0

    def turn(self) -> list[tuple[int, list[Any]]]:
        """One round: (input index, samples) for every input that had some, in this turn's order."""
        self.ready.clear()  # before looking, so a push during the round makes the next wait return at once
        n, out = len(self.sources), []
        for j in range(n):
            i = (self._start + j) % n
            batch = self.sources[i].take(self.per_turn[i])
            if batch:
                out.append((i, batch))
        self._start = (self._start + 1) % max(1, n)
        self.turns += 1
        return out

    def run(self, running: Callable[[], bool], poll_s: float = 0.2) -> Iterator[tuple[int, list[Any]]]:
        for s in self.sources:
            s.add_waker(self.ready)
        try:
            while running():
                served = self.turn()
                yield from served
                if not served:
                    self.idle_waits += 1
                    self._wait(self.ready, poll_s)
        finally:
            for s in self.sources:
                s.remove_waker(self.ready)
