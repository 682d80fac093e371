"""The store's folder and database handle: per-thread connections, write transactions, meta keys, classes.

Every table module (proposals, labels, ground truth, GP runs) builds on `StoreDB`; `ProposalStore` (the
package's ``__init__``) is all of them together.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

from common.categories import CATEGORIES
from services.labeler.store.base import Durability, LabelerError
from services.labeler.store.blobs import BlobStore
from services.labeler.store.schema import DB_NAME, SCHEMA, connect, create_tables


class StoreDB:
    """Thread-safe: one SQLite connection per thread; writes are serialised by a lock (and SQLite's own)."""

    def __init__(
        self,
        root: str | Path,
        durability: Durability = "full",
        classes: Sequence[str] | None = None,
        create: bool = True,
    ):
        if durability not in ("full", "normal"):
            raise LabelerError(f"durability: expected 'full' or 'normal', got {durability!r}")
        self.root = Path(root)
        if not create and not (self.root / DB_NAME).exists():
            raise LabelerError(f"store: no labeler store at {self.root} (missing {DB_NAME})")
        if self.root.exists() and not self.root.is_dir():
            raise LabelerError(f"store: {self.root} is a file, not a store folder")
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise LabelerError(f"store: cannot create the store folder {self.root} ({e.strerror or e})") from None
        self.durability = durability
        self.blobs = BlobStore(self.root / "blobs", durability)
        self._local = threading.local()
        self._write_lock = threading.RLock()
        self._conns: list[sqlite3.Connection] = []
        try:
            create_tables(self.db)
            stored = self.get_meta("classes")
        except sqlite3.DatabaseError as e:  # a truncated or foreign file where labeler.db should be
            self.close()
            raise LabelerError(f"store: {self.root / DB_NAME} is not a readable labeler database ({e})") from None
        if stored is None:
            self.set_meta("classes", json.dumps(list(classes or CATEGORIES)))
            self.set_meta("schema", str(SCHEMA))
        elif classes is not None and list(classes) != json.loads(stored):
            raise LabelerError(
                f"classes: store {self.root} was created with {json.loads(stored)}, not {list(classes)}"
            )
        self.classes: list[str] = json.loads(self.get_meta("classes"))

    # --- connections --------------------------------------------------------------------------------
    @property
    def db(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = connect(self.root / DB_NAME, self.durability)
            self._local.conn = conn
            self._conns.append(conn)
        return conn

    @contextlib.contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (BEGIN IMMEDIATE ... COMMIT); committed, and durable, when the block exits."""
        with self._write_lock:
            db = self.db
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    def close(self) -> None:
        for c in self._conns:
            with contextlib.suppress(Exception):
                c.close()
        self._conns.clear()
        self._local = threading.local()

    def integrity_check(self) -> str:
        return str(self.db.execute("PRAGMA integrity_check").fetchone()[0])

    # --- meta and classes ----------------------------------------------------------------------------
    def get_meta(self, key: str) -> str | None:
        row = self.db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else row[0]

    def set_meta(self, key: str, value: str) -> None:
        with self.write() as db:
            db.execute(
                "INSERT INTO meta(key, value) VALUES(?, ?) ON CONFLICT(key) DO UPDATE SET value=excluded.value",
                (key, value),
            )

    def check_class(self, label: str) -> str:
        if label not in self.classes:
            raise LabelerError(f"class: unknown class {label!r}; known: {', '.join(self.classes)}")
        return label
