"""A small durable outbox: messages kept on disk until their receiver acknowledges them, resent until then.

The segmenter keeps every proposal set it publishes here (services/segmenter/node.py) until the labeler
says it stored it (a `ProposalAck` on ``keys.proposal_acks(camera)``, or the `Ack` of a resend), so a
labeler that is killed, restarted or unreachable loses nothing: an entry not acknowledged within
``resend_after_s`` of its last sending is sent again through the labeler's acknowledged ``ingest`` request,
oldest first, and an outbox reopened after a segmenter restart resends what it still holds.

One SQLite file (WAL). ``durability="normal"`` survives the process being killed (what the target asks); "full"
also survives power loss, at an fsync per message. Bounded on disk (``max_bytes``, ``max_items``): past the
bound the oldest entries are removed and counted (``overflow``, kept across restarts), never silently. An
entry the receiver refuses (``Ack.ok`` false: a set it will never take) is removed and counted
(``refused``). Thread-safe (one connection behind a lock): the node adds, the ack subscriber acks, the
resender sends.
"""

from __future__ import annotations

import contextlib
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

DEFAULT_MAX_BYTES = 512 << 20
DEFAULT_MAX_ITEMS = 100_000
COUNTERS = ("overflow", "acked", "resent", "refused", "armed")  # armed: 0/1, see `arm`

_DDL = """
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT UNIQUE NOT NULL, key TEXT NOT NULL,
    payload BLOB NOT NULL, size INTEGER NOT NULL, created REAL NOT NULL, sent REAL NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
"""


class OutboxError(RuntimeError):
    pass


@dataclass
class Entry:
    id: str
    key: str
    payload: bytes
    created: float
    sent: float
    attempts: int


class Outbox:
    def __init__(
        self,
        path: str | Path,
        max_bytes: int = DEFAULT_MAX_BYTES,
        max_items: int = DEFAULT_MAX_ITEMS,
        durability: Literal["normal", "full"] = "normal",
        clock: Callable[[], float] = time.time,
    ):
        if max_bytes < 1 or max_items < 1:
            raise OutboxError(f"outbox bounds: need >= 1, got max_bytes={max_bytes}, max_items={max_items}")
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=10)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={'FULL' if durability == 'full' else 'NORMAL'}")
            self._db.executescript(_DDL)
            n, size = self._db.execute("SELECT count(*), coalesce(sum(size), 0) FROM outbox").fetchone()
            stored = dict(self._db.execute("SELECT name, value FROM counters").fetchall())
        except (OSError, sqlite3.Error) as e:
            raise OutboxError(f"outbox: cannot open {self.path}: {e}") from e
        self.max_bytes, self.max_items, self.clock = max_bytes, max_items, clock
        self._lock = threading.Lock()
        self.pending, self.bytes = int(n), int(size)
        self.counters = {name: int(stored.get(name, 0)) for name in COUNTERS}

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One transaction under the lock (one commit: one fsync at most)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _bump(self, name: str, n: int) -> None:
        if n:
            self.counters[name] += n
            self._db.execute(
                "INSERT INTO counters(name, value) VALUES(?, ?) "
                "ON CONFLICT(name) DO UPDATE SET value = value + excluded.value",
                (name, n),
            )

    def add(self, msg_id: str, key: str, payload: bytes) -> int:
        """Keep a message (durable when this returns, already counted as sent now); returns how many old
        entries the bounds pushed out. Adding an id again is a no-op."""
        if not msg_id:
            raise OutboxError("outbox: a message needs an id")
        now = self.clock()
        with self._tx():
            cur = self._db.execute(
                "INSERT OR IGNORE INTO outbox(id, key, payload, size, created, sent) VALUES(?,?,?,?,?,?)",
                (msg_id, key, payload, len(payload), now, now),
            )
            if cur.rowcount:
                self.pending += 1
                self.bytes += len(payload)
            evicted = 0
            while self.pending > 1 and (self.pending > self.max_items or self.bytes > self.max_bytes):
                row = self._db.execute("SELECT seq, size FROM outbox ORDER BY seq LIMIT 1").fetchone()
                self._db.execute("DELETE FROM outbox WHERE seq = ?", (row[0],))
                self.pending -= 1
                self.bytes -= row[1]
                evicted += 1
            self._bump("overflow", evicted)
        return evicted

    def _remove(self, ids: Iterable[str], counter: str) -> int:
        ids = list(dict.fromkeys(i for i in ids if i))
        removed = 0
        with self._tx():
            for i in range(0, len(ids), 500):
                part = ids[i : i + 500]
                marks = ",".join("?" * len(part))
                n, size = self._db.execute(
                    f"SELECT count(*), coalesce(sum(size), 0) FROM outbox WHERE id IN ({marks})", part
                ).fetchone()
                self._db.execute(f"DELETE FROM outbox WHERE id IN ({marks})", part)
                removed += n
                self.pending -= n
                self.bytes -= size
            self._bump(counter, removed)
        return removed

    def ack(self, ids: Iterable[str]) -> int:
        """The receiver has these: forget them (counted ``acked``). Unknown ids (another sender's, already
        acked) are ignored."""
        return self._remove(ids, "acked")

    def count(self, name: str, n: int = 1) -> None:
        """Add to one of the persisted counters (``resent``: entries the receiver took after a resend)."""
        with self._tx():
            self._bump(name, n)

    def refuse(self, ids: Iterable[str]) -> int:
        """The receiver will never take these: forget them, counted."""
        return self._remove(ids, "refused")

    @property
    def armed(self) -> bool:
        return bool(self.counters["armed"])

    def arm(self) -> None:
        """Note, for good (kept across restarts), that a receiver exists: a sender may keep nothing before
        it has ever seen one, so a deployment without a receiver does not write every message to disk."""
        if not self.armed:
            with self._tx():
                self._bump("armed", 1)

    def due(self, resend_after_s: float, limit: int = 64) -> list[Entry]:
        """Entries not acknowledged within `resend_after_s` of their last sending, oldest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id, key, payload, created, sent, attempts FROM outbox WHERE sent <= ? "
                "ORDER BY seq LIMIT ?",
                (self.clock() - resend_after_s, limit),
            ).fetchall()
        return [Entry(r[0], r[1], bytes(r[2]), r[3], r[4], r[5]) for r in rows]

    def mark_sent(self, ids: Iterable[str]) -> None:
        ids = list(ids)
        with self._tx():
            self._db.executemany(
                "UPDATE outbox SET sent = ?, attempts = attempts + 1 WHERE id = ?",
                [(self.clock(), i) for i in ids],
            )

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"pending": self.pending, "bytes": self.bytes, **self.counters}

    def close(self) -> None:
        with self._lock:
            self._db.close()


Send = Callable[[Entry], bool | None]  # True: acknowledged, False: refused for good, None: no answer


def resend_due(outbox: Outbox, send: Send, resend_after_s: float, limit: int = 64) -> dict[str, int]:
    """One resend round: every due entry, oldest first, until the receiver stops answering (then the rest
    waits for the next round). Returns what happened."""
    out = {"resent": 0, "refused": 0, "unanswered": 0}
    for e in outbox.due(resend_after_s, limit):
        res = send(e)
        if res is None:
            outbox.mark_sent([e.id])  # wait resend_after_s before this one again
            out["unanswered"] += 1
            break
        if res:
            outbox.ack([e.id])  # (the receiver's ack stream may have been quicker: then this removes nothing)
            outbox.count("resent")
            out["resent"] += 1
        else:
            outbox.refuse([e.id])
            out["refused"] += 1
    return out
