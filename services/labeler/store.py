"""The proposal store: SQLite (WAL) for metadata and label history, content-addressed files for blobs.

Layout of a store folder::

    labeler.db          SQLite in WAL mode: proposals, label events + history, current labels, GP runs and
                        decisions, ground truth, the train-job queue (queue.py), meta
    blobs/ab/abcdef...  content-addressed blobs (sha256 of the bytes): RGB crop (PNG), depth crop (16-bit PNG),
                        mask (msgpack RLE), optional point sample (.npy bytes)
    features/           the feature store (features.py)
    gp/                 fitted GP models (core.py)

Durability (the fsync policy, ``durability=``):

* ``"full"`` (default): every new blob is written to a temporary file, made durable, renamed into place and
  the rename made durable *before* the SQLite transaction that references it commits (on Linux one
  ``syncfs`` per step for the whole batch, else an fsync per file and folder); SQLite runs with
  ``synchronous=FULL`` so a commit is on disk (WAL fsynced) when ``commit()`` returns. Callers acknowledge
  only after the method that stored the data returned, so an acknowledged proposal or label survives
  ``kill -9`` and power loss.
* ``"normal"``: no blob fsync, ``synchronous=NORMAL``. Still safe under ``kill -9`` (the OS page cache
  outlives the process), not under power loss. Faster on slow disks.

A crash can leave an orphan blob (written, never committed): harmless, `gc_blobs` removes them. It can never
leave a committed row pointing at a missing blob, because blobs are durable before the row commits.

Idempotent on re-delivery: a proposal whose ``proposal_id`` is already stored is skipped (first copy wins).

Labels have a full history: one *event* (manual | gp | import, user, stamp) labels one or many proposals;
``current_labels`` is the materialised latest non-undone entry per proposal, kept in the same transaction.
``undo`` marks an event undone and recomputes the current label of the proposals it touched.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import os
import sqlite3
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import msgpack
import numpy as np

from common.categories import CATEGORIES
from common.messages import Proposal, ProposalSet, RLEMask

Durability = Literal["full", "normal"]
LabelSource = Literal["manual", "gp", "import"]
SOURCES = ("manual", "gp", "import")
DB_NAME = "labeler.db"
SCHEMA = 1
BUSY_TIMEOUT_MS = 30_000  # several processes (CLI beside a running node) may write the same store


class LabelerError(ValueError):
    """Bad input to the labeler (unknown proposal id, unknown class, malformed file...): the text says which."""


_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS proposals (
    id INTEGER PRIMARY KEY,              -- row of the feature store (id - 1)
    proposal_id TEXT NOT NULL UNIQUE,
    camera_id TEXT NOT NULL, video TEXT NOT NULL, seq INTEGER NOT NULL, frame_index INTEGER NOT NULL,
    idx INTEGER NOT NULL, stamp REAL NOT NULL, frame_stamp REAL NOT NULL,
    image_h INTEGER NOT NULL, image_w INTEGER NOT NULL, depth_scale REAL NOT NULL, method TEXT NOT NULL,
    box TEXT NOT NULL, centroid TEXT NOT NULL, extent TEXT NOT NULL, num_points INTEGER NOT NULL,
    score REAL NOT NULL, area INTEGER NOT NULL, crop_size INTEGER NOT NULL,
    rgb_blob TEXT NOT NULL, depth_blob TEXT NOT NULL, mask_blob TEXT NOT NULL, points_blob TEXT,
    ingested REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS proposals_video ON proposals(video);
CREATE TABLE IF NOT EXISTS label_events (
    event_id TEXT PRIMARY KEY, seq INTEGER NOT NULL UNIQUE, source TEXT NOT NULL, user TEXT NOT NULL,
    stamp REAL NOT NULL, gp_model_id TEXT, note TEXT NOT NULL DEFAULT '', undone REAL
);
CREATE TABLE IF NOT EXISTS label_history (
    hid INTEGER PRIMARY KEY AUTOINCREMENT, event_id TEXT NOT NULL REFERENCES label_events(event_id),
    proposal_id TEXT NOT NULL REFERENCES proposals(proposal_id), label TEXT, confidence REAL
);
CREATE INDEX IF NOT EXISTS history_pid ON label_history(proposal_id, hid);
CREATE INDEX IF NOT EXISTS history_event ON label_history(event_id);
CREATE TABLE IF NOT EXISTS current_labels (
    proposal_id TEXT PRIMARY KEY REFERENCES proposals(proposal_id), label TEXT NOT NULL, source TEXT NOT NULL,
    confidence REAL, gp_model_id TEXT, event_id TEXT NOT NULL, stamp REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS ground_truth (proposal_id TEXT PRIMARY KEY, label TEXT);
CREATE TABLE IF NOT EXISTS gp_runs (
    run_id TEXT PRIMARY KEY, stamp REAL NOT NULL, gp_model_id TEXT NOT NULL, feature_model TEXT NOT NULL,
    tau REAL NOT NULL, policy TEXT NOT NULL, n_train INTEGER NOT NULL, event_id TEXT, report TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS gp_decisions (
    run_id TEXT NOT NULL, proposal_id TEXT NOT NULL, label TEXT, confidence REAL NOT NULL, top TEXT NOT NULL,
    runner_up TEXT, runner_up_confidence REAL, n_passing INTEGER NOT NULL, reason TEXT NOT NULL,
    entropy REAL NOT NULL, gp_model_id TEXT NOT NULL, PRIMARY KEY (run_id, proposal_id)
);
CREATE INDEX IF NOT EXISTS gp_decisions_entropy ON gp_decisions(run_id, entropy);
"""


@dataclass
class IngestResult:
    new: list[str] = field(default_factory=list)
    duplicate: list[str] = field(default_factory=list)


@dataclass
class ProposalRecord:
    id: int
    proposal_id: str
    camera_id: str
    video: str
    seq: int
    frame_index: int
    index: int
    stamp: float
    image_size: tuple[int, int]
    depth_scale: float
    method: str
    box: tuple[int, int, int, int]
    centroid: tuple[float, float, float]
    extent: tuple[float, float, float]
    num_points: int
    score: float
    area: int
    crop_size: int
    rgb_blob: str
    depth_blob: str
    mask_blob: str
    points_blob: str | None
    label: str | None = None
    label_source: str | None = None
    label_confidence: float | None = None
    gp_model_id: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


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


# --- blob codecs ----------------------------------------------------------------------------------------


def encode_rgb(a: np.ndarray) -> bytes:
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise LabelerError(f"rgb_crop: expected (S, S, 3) uint8, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise LabelerError(f"rgb_crop: could not PNG-encode {a.shape}")
    return buf.tobytes()


def encode_depth(a: np.ndarray) -> bytes:
    if a.ndim != 2 or a.dtype != np.uint16:
        raise LabelerError(f"depth_crop: expected (S, S) uint16, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise LabelerError(f"depth_crop: could not PNG-encode {a.shape}")
    return buf.tobytes()


def decode_rgb(b: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])


def decode_depth(b: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)


def encode_mask(m: RLEMask) -> bytes:
    counts = np.asarray(m.counts, dtype="<u4")
    return msgpack.packb({"size": [int(m.size[0]), int(m.size[1])], "counts": counts.tobytes()})


def decode_mask(b: bytes) -> RLEMask:
    d = msgpack.unpackb(b)
    return RLEMask(size=tuple(d["size"]), counts=np.frombuffer(d["counts"], dtype="<u4").copy())


def encode_points(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes() + np.array([a.shape[0]], "<u8").tobytes()


def decode_points(b: bytes) -> np.ndarray:
    n = int(np.frombuffer(b[-8:], "<u8")[0])
    return np.frombuffer(b[:-8], "<f4").reshape(n, 3).copy()


# --- the store ------------------------------------------------------------------------------------------


class ProposalStore:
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
        self.root.mkdir(parents=True, exist_ok=True)
        self.durability = durability
        self.blobs = BlobStore(self.root / "blobs", durability)
        self._local = threading.local()
        self._write_lock = threading.RLock()
        self._conns: list[sqlite3.Connection] = []
        conn = self.db
        conn.executescript(_DDL)
        from services.labeler.queue import QUEUE_DDL  # the job queue lives in the same database

        conn.executescript(QUEUE_DDL)
        stored = self.get_meta("classes")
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
            conn = sqlite3.connect(
                self.root / DB_NAME,
                timeout=BUSY_TIMEOUT_MS / 1000,
                isolation_level=None,
                check_same_thread=False,
            )
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute(f"PRAGMA synchronous={'FULL' if self.durability == 'full' else 'NORMAL'}")
            conn.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            conn.execute("PRAGMA foreign_keys=ON")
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

    def get_meta(self, key: str) -> str | None:
        row = self.db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else row[0]

    def set_meta(self, key: str, value: str) -> None:
        with self.write() as db:
            db.execute(
                "INSERT INTO meta(key, value) VALUES(?, ?) ON CONFLICT(key) DO UPDATE SET value=excluded.value",
                (key, value),
            )

    # --- ingest -------------------------------------------------------------------------------------
    def ingest(self, pset: ProposalSet) -> IngestResult:
        """Store every proposal of a set; already stored ids are skipped. Durable when this returns."""
        return self.ingest_many([pset])[0]

    def ingest_many(self, psets: Sequence[ProposalSet]) -> list[IngestResult]:
        """Several sets in one blob flush and one transaction (group commit); durable when this returns."""
        results, todo = [], []
        for pset in psets:
            if not isinstance(pset, ProposalSet):
                raise LabelerError(f"ingest: expected a ProposalSet, got {type(pset).__name__}")
            ids = [p.proposal_id for p in pset.proposals]
            if len(set(ids)) != len(ids):
                dup = next(i for i in ids if ids.count(i) > 1)
                raise LabelerError(f"ingest: proposal_id {dup!r} appears twice in one ProposalSet")
            res = IngestResult()
            results.append(res)
            known = self._known(ids) if ids else set()
            res.duplicate = [i for i in ids if i in known]
            todo += [(res, pset, p) for p in pset.proposals if p.proposal_id not in known]
        # one proposal id in two sets of the batch: the first copy wins
        firsts: dict[str, tuple] = {}
        for item in todo:
            if item[2].proposal_id in firsts:
                item[0].duplicate.append(item[2].proposal_id)
            else:
                firsts[item[2].proposal_id] = item
        todo = list(firsts.values())
        if not todo:
            return results
        encoded = [self._encode(p) for _, _, p in todo]
        flat = [b for e in encoded for b in e if b is not None]
        digests = iter(self.blobs.put_many(flat))  # durable before the rows that point at them commit
        now = time.time()
        rows = {}
        for (res, pset, p), enc in zip(todo, encoded, strict=True):
            rgb, dep, msk = next(digests), next(digests), next(digests)
            pts = next(digests) if enc[3] is not None else None
            rows[p.proposal_id] = (res, (
                p.proposal_id, pset.camera_id, pset.video, pset.seq, pset.frame_index, p.index, pset.stamp,
                pset.frame_stamp, pset.image_size[0], pset.image_size[1], pset.depth_scale, pset.method,
                json.dumps(list(p.box)), json.dumps(list(p.centroid)), json.dumps(list(p.extent)), p.num_points,
                float(p.score), int(np.asarray(p.mask.counts, np.int64)[1::2].sum()), int(p.rgb_crop.shape[0]),
                rgb, dep, msk, pts, now,
            ))  # fmt: skip
        with self.write() as db:
            # another process may have stored some since the first check: decide inside the transaction
            raced = self._known(list(rows))
            db.executemany(
                "INSERT INTO proposals(proposal_id, camera_id, video, seq, frame_index, idx, stamp, "
                "frame_stamp, image_h, image_w, depth_scale, method, box, centroid, extent, num_points, score, area, "
                "crop_size, rgb_blob, depth_blob, mask_blob, points_blob, ingested) "
                "VALUES(?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                [row for pid, (_, row) in rows.items() if pid not in raced],
            )
        for pid, (res, _) in rows.items():
            (res.duplicate if pid in raced else res.new).append(pid)
        return results

    def _known(self, ids: Sequence[str]) -> set[str]:
        out: set[str] = set()
        for i in range(0, len(ids), 500):
            part = ids[i : i + 500]
            q = f"SELECT proposal_id FROM proposals WHERE proposal_id IN ({','.join('?' * len(part))})"
            out.update(r[0] for r in self.db.execute(q, part))
        return out

    @staticmethod
    def _encode(p: Proposal) -> tuple[bytes, bytes, bytes, bytes | None]:
        rgb, dep = np.asarray(p.rgb_crop), np.asarray(p.depth_crop)
        if rgb.shape[:2] != dep.shape[:2]:
            raise LabelerError(
                f"proposal {p.proposal_id}: rgb_crop {rgb.shape} and depth_crop {dep.shape} differ"
            )
        pts = None if p.points is None else encode_points(np.asarray(p.points))
        return encode_rgb(rgb), encode_depth(dep), encode_mask(p.mask), pts

    # --- reading ------------------------------------------------------------------------------------
    def count(self) -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM proposals").fetchone()[0])

    def max_row(self) -> int:
        return int(self.db.execute("SELECT COALESCE(MAX(id), 0) FROM proposals").fetchone()[0])

    _SELECT = (
        "SELECT p.*, c.label AS label, c.source AS label_source, c.confidence AS label_confidence, "
        "c.gp_model_id AS gp_model_id FROM proposals p LEFT JOIN current_labels c ON c.proposal_id = p.proposal_id"
    )

    @staticmethod
    def _record(r: sqlite3.Row) -> ProposalRecord:
        return ProposalRecord(
            id=r["id"],
            proposal_id=r["proposal_id"],
            camera_id=r["camera_id"],
            video=r["video"],
            seq=r["seq"],
            frame_index=r["frame_index"],
            index=r["idx"],
            stamp=r["stamp"],
            image_size=(r["image_h"], r["image_w"]),
            depth_scale=r["depth_scale"],
            method=r["method"],
            box=tuple(json.loads(r["box"])),
            centroid=tuple(json.loads(r["centroid"])),
            extent=tuple(json.loads(r["extent"])),
            num_points=r["num_points"],
            score=r["score"],
            area=r["area"],
            crop_size=r["crop_size"],
            rgb_blob=r["rgb_blob"],
            depth_blob=r["depth_blob"],
            mask_blob=r["mask_blob"],
            points_blob=r["points_blob"],
            label=r["label"],
            label_source=r["label_source"],
            label_confidence=r["label_confidence"],
            gp_model_id=r["gp_model_id"],
        )

    def get(self, proposal_id: str) -> ProposalRecord:
        r = self.db.execute(self._SELECT + " WHERE p.proposal_id=?", (proposal_id,)).fetchone()
        if r is None:
            raise LabelerError(f"proposal_id: unknown proposal {proposal_id!r}")
        return self._record(r)

    def get_by_row(self, row_id: int) -> ProposalRecord:
        r = self.db.execute(self._SELECT + " WHERE p.id=?", (int(row_id),)).fetchone()
        if r is None:
            raise LabelerError(f"id: no proposal with row id {row_id}")
        return self._record(r)

    def _where(self, video, labelled, label, source, ids, sources=None, uncertain=False) -> tuple[str, list]:
        where, args = [], []
        if video:
            where.append("p.video = ?")
            args.append(video)
        if labelled is True:
            where.append("c.label IS NOT NULL")
        elif labelled is False:
            where.append("c.label IS NULL")
        if label is not None:
            self.check_class(label)
            where.append("c.label = ?")
            args.append(label)
        for src in [source] if source is not None else list(sources or []):
            if src not in SOURCES:
                raise LabelerError(f"source: expected one of {SOURCES}, got {src!r}")
        if source is not None:
            where.append("c.source = ?")
            args.append(source)
        if sources:
            where.append(f"c.source IN ({','.join('?' * len(sources))})")
            args.extend(sources)
        if uncertain:  # the last propagation left it unassigned, or more than one category passed tau
            where.append(
                "EXISTS (SELECT 1 FROM gp_decisions d WHERE d.proposal_id = p.proposal_id AND d.run_id = "
                "(SELECT value FROM meta WHERE key = 'last_gp_run') AND (d.reason != 'assigned' OR d.n_passing > 1))"
            )
        if ids is not None:
            where.append(f"p.proposal_id IN ({','.join('?' * len(ids))})")
            args.extend(ids)
        return (" WHERE " + " AND ".join(where) if where else ""), args

    def query(
        self,
        video: str | None = None,
        labelled: bool | None = None,
        label: str | None = None,
        source: str | None = None,
        ids: Sequence[str] | None = None,
        limit: int | None = None,
        offset: int = 0,
        sources: Sequence[str] | None = None,
        uncertain: bool = False,
    ) -> list[ProposalRecord]:
        """Proposals in ingest order, filtered: video, labelled yes/no, current label, label source(s), GP-uncertain."""
        where, args = self._where(video, labelled, label, source, ids, sources, uncertain)
        q = self._SELECT + where + " ORDER BY p.id"
        if limit is not None:
            q += " LIMIT ? OFFSET ?"
            args += [int(limit), int(offset)]
        return [self._record(r) for r in self.db.execute(q, args)]

    def count_where(
        self,
        video: str | None = None,
        labelled: bool | None = None,
        label: str | None = None,
        source: str | None = None,
        sources: Sequence[str] | None = None,
        uncertain: bool = False,
    ) -> int:
        where, args = self._where(video, labelled, label, source, None, sources, uncertain)
        q = (
            "SELECT COUNT(*) FROM proposals p LEFT JOIN current_labels c ON c.proposal_id = p.proposal_id"
            + where
        )
        return int(self.db.execute(q, args).fetchone()[0])

    def rows_for(self, ids: Sequence[str]) -> dict[str, int]:
        out: dict[str, int] = {}
        for i in range(0, len(ids), 500):
            part = list(ids[i : i + 500])
            q = f"SELECT proposal_id, id FROM proposals WHERE proposal_id IN ({','.join('?' * len(part))})"
            out.update({r[0]: r[1] for r in self.db.execute(q, part)})
        return out

    def set_capture(self, video: str, label: str | None) -> None:
        """Declare what a video was recorded with (one category: the paper's controlled capture); None clears."""
        if not video:
            raise LabelerError("video: empty video name")
        if label is not None and label not in self.classes:
            raise LabelerError(f"label: unknown class {label!r}; known: {', '.join(self.classes)}")
        if label is None:
            with self.db:
                self.db.execute("DELETE FROM meta WHERE key=?", (f"capture:{video}",))
        else:
            self.set_meta(f"capture:{video}", label)

    def captures(self) -> dict[str, str]:
        rows = self.db.execute("SELECT key, value FROM meta WHERE key LIKE 'capture:%'").fetchall()
        return {k[len("capture:") :]: v for k, v in rows}

    def videos_of(self, proposal_ids: list[str]) -> list[str]:
        vids = dict(self.db.execute("SELECT proposal_id, video FROM proposals").fetchall())
        return [vids.get(pid, "") or "" for pid in proposal_ids]

    def all_rows(self) -> list[tuple[int, str]]:
        return [(r[0], r[1]) for r in self.db.execute("SELECT id, proposal_id FROM proposals ORDER BY id")]

    def videos(self) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT DISTINCT video FROM proposals ORDER BY video")]

    def crops(self, rec: ProposalRecord) -> tuple[np.ndarray, np.ndarray]:
        return decode_rgb(self.blobs.get(rec.rgb_blob)), decode_depth(self.blobs.get(rec.depth_blob))

    def mask(self, rec: ProposalRecord) -> RLEMask:
        return decode_mask(self.blobs.get(rec.mask_blob))

    def points(self, rec: ProposalRecord) -> np.ndarray | None:
        return None if rec.points_blob is None else decode_points(self.blobs.get(rec.points_blob))

    def gc_blobs(self) -> int:
        """Remove blobs no proposal references (left by a crash between blob write and commit)."""
        used = set()
        for r in self.db.execute("SELECT rgb_blob, depth_blob, mask_blob, points_blob FROM proposals"):
            used.update(x for x in r if x)
        removed = 0
        for p in self.blobs.root.glob("*/*"):
            if p.name not in used:
                p.unlink(missing_ok=True)
                removed += 1
        return removed

    # --- labels -------------------------------------------------------------------------------------
    def check_class(self, label: str) -> str:
        if label not in self.classes:
            raise LabelerError(f"class: unknown class {label!r}; known: {', '.join(self.classes)}")
        return label

    def check_ids(self, ids: Sequence[str]) -> None:
        if not ids:
            raise LabelerError("proposal_ids: empty list")
        known = self._known(list(ids))
        missing = [i for i in ids if i not in known]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise LabelerError(f"proposal_id: unknown proposal {missing[0]!r}{more}")

    def label(
        self,
        ids: Sequence[str],
        label: str | None,
        source: LabelSource = "manual",
        confidence: float | Sequence[float] | None = None,
        gp_model_id: str | None = None,
        user: str = "",
        event_id: str | None = None,
        note: str = "",
    ) -> str:
        """One event giving ``label`` (None = remove) to every id; returns the event id. Durable on return.

        Re-sending an event with the same ``event_id`` is a no-op (idempotent over the bus)."""
        return self.label_many(
            [(i, label) for i in ids], source, confidence, gp_model_id, user, event_id, note
        )

    def label_many(
        self,
        items: Sequence[tuple[str, str | None]],
        source: LabelSource = "manual",
        confidence: float | Sequence[float] | None = None,
        gp_model_id: str | None = None,
        user: str = "",
        event_id: str | None = None,
        note: str = "",
        protect: Sequence[str] = (),
    ) -> str:
        """One event with a (possibly different) label per proposal.

        ``protect``: label sources this event must not overwrite, decided inside the transaction (GP
        propagation passes ("manual", "import") so a person's label given while the GP was fitting wins)."""
        if source not in SOURCES:
            raise LabelerError(f"source: expected one of {SOURCES}, got {source!r}")
        ids = [i for i, _ in items]
        if len(set(ids)) != len(ids):
            raise LabelerError("proposal_ids: an id appears twice in one label event")
        for _, lab in items:
            if lab is not None:
                self.check_class(lab)
        self.check_ids(ids)
        if confidence is None or isinstance(confidence, int | float):
            confs = [None if confidence is None else float(confidence)] * len(items)
        else:
            confs = [None if c is None else float(c) for c in confidence]
            if len(confs) != len(items):
                raise LabelerError(f"confidence: {len(confs)} values for {len(items)} proposals")
        for c in confs:
            if c is not None and not (0.0 <= c <= 1.0):
                raise LabelerError(f"confidence: {c} is not in [0, 1]")
        if source == "gp" and not gp_model_id:
            raise LabelerError("gp_model_id: a 'gp' label needs the id of the GP model that gave it")
        event_id = event_id or uuid.uuid4().hex
        now = time.time()
        with self.write() as db:
            if db.execute("SELECT 1 FROM label_events WHERE event_id=?", (event_id,)).fetchone():
                return event_id
            if protect:
                kept = set()
                for k in range(0, len(ids), 500):
                    part = ids[k : k + 500]
                    q = (
                        f"SELECT proposal_id FROM current_labels WHERE proposal_id IN ({','.join('?' * len(part))}) "
                        f"AND source IN ({','.join('?' * len(protect))})"
                    )
                    kept.update(r[0] for r in db.execute(q, [*part, *protect]))
                if kept:
                    pairs = [(it, c) for it, c in zip(items, confs, strict=True) if it[0] not in kept]
                    items, confs = [p for p, _ in pairs], [c for _, c in pairs]
            seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM label_events").fetchone()[0]
            db.execute(
                "INSERT INTO label_events(event_id, seq, source, user, stamp, gp_model_id, note) VALUES(?,?,?,?,?,?,?)",
                (event_id, seq, source, user, now, gp_model_id, note),
            )
            db.executemany(
                "INSERT INTO label_history(event_id, proposal_id, label, confidence) VALUES(?,?,?,?)",
                [(event_id, i, lab, c) for (i, lab), c in zip(items, confs, strict=True)],
            )
            removed = [(i,) for i, lab in items if lab is None]
            db.executemany("DELETE FROM current_labels WHERE proposal_id=?", removed)
            db.executemany(
                "INSERT INTO current_labels(proposal_id, label, source, confidence, gp_model_id, event_id, stamp) "
                "VALUES(?,?,?,?,?,?,?) ON CONFLICT(proposal_id) DO UPDATE SET label=excluded.label, "
                "source=excluded.source, confidence=excluded.confidence, gp_model_id=excluded.gp_model_id, "
                "event_id=excluded.event_id, stamp=excluded.stamp",
                [
                    (i, lab, source, c, gp_model_id, event_id, now)
                    for (i, lab), c in zip(items, confs, strict=True)
                    if lab is not None
                ],
            )
        return event_id

    def events(self, limit: int = 50, include_undone: bool = True) -> list[dict[str, Any]]:
        q = (
            "SELECT e.*, (SELECT COUNT(*) FROM label_history h WHERE h.event_id=e.event_id) AS n "
            "FROM label_events e"
            + ("" if include_undone else " WHERE e.undone IS NULL")
            + " ORDER BY seq DESC LIMIT ?"
        )
        return [dict(r) for r in self.db.execute(q, (int(limit),))]

    def history(self, proposal_id: str) -> list[dict[str, Any]]:
        self.check_ids([proposal_id])
        q = (
            "SELECT h.hid, h.label, h.confidence, e.event_id, e.source, e.user, e.stamp, e.gp_model_id, e.undone "
            "FROM label_history h JOIN label_events e ON e.event_id=h.event_id WHERE h.proposal_id=? ORDER BY h.hid"
        )
        return [dict(r) for r in self.db.execute(q, (proposal_id,))]

    def undo(
        self, event_id: str | None = None, source: str | None = None, user: str | None = None
    ) -> dict[str, Any]:
        """Undo one label event (default: the latest one not undone, optionally of a source/user).

        The proposals it touched fall back to their previous non-undone label (or none)."""
        with self.write() as db:
            if event_id is None:
                q, args = "SELECT * FROM label_events WHERE undone IS NULL", []
                if source is not None:
                    if source not in SOURCES:
                        raise LabelerError(f"source: expected one of {SOURCES}, got {source!r}")
                    q += " AND source=?"
                    args.append(source)
                if user is not None:
                    q += " AND user=?"
                    args.append(user)
                ev = db.execute(q + " ORDER BY seq DESC LIMIT 1", args).fetchone()
                if ev is None:
                    raise LabelerError("undo: there is no label event to undo")
            else:
                ev = db.execute("SELECT * FROM label_events WHERE event_id=?", (event_id,)).fetchone()
                if ev is None:
                    raise LabelerError(f"event_id: unknown label event {event_id!r}")
                if ev["undone"] is not None:
                    raise LabelerError(f"event_id: label event {event_id!r} is already undone")
            db.execute("UPDATE label_events SET undone=? WHERE event_id=?", (time.time(), ev["event_id"]))
            pids = [
                r[0]
                for r in db.execute(
                    "SELECT proposal_id FROM label_history WHERE event_id=?", (ev["event_id"],)
                )
            ]
            for pid in pids:
                self._recompute_current(db, pid)
        return {"event_id": ev["event_id"], "source": ev["source"], "proposal_ids": pids}

    @staticmethod
    def _recompute_current(db: sqlite3.Connection, pid: str) -> None:
        r = db.execute(
            "SELECT h.label, h.confidence, e.source, e.gp_model_id, e.event_id, e.stamp FROM label_history h "
            "JOIN label_events e ON e.event_id=h.event_id WHERE h.proposal_id=? AND e.undone IS NULL "
            "ORDER BY h.hid DESC LIMIT 1",
            (pid,),
        ).fetchone()
        db.execute("DELETE FROM current_labels WHERE proposal_id=?", (pid,))
        if r is not None and r["label"] is not None:
            db.execute(
                "INSERT INTO current_labels(proposal_id, label, source, confidence, gp_model_id, event_id, stamp) "
                "VALUES(?,?,?,?,?,?,?)",
                (pid, r["label"], r["source"], r["confidence"], r["gp_model_id"], r["event_id"], r["stamp"]),
            )

    def current_labels(self, sources: Sequence[str] | None = None) -> list[dict[str, Any]]:
        q = "SELECT c.*, p.id AS row FROM current_labels c JOIN proposals p ON p.proposal_id=c.proposal_id"
        args: list[Any] = []
        if sources:
            q += f" WHERE c.source IN ({','.join('?' * len(sources))})"
            args = list(sources)
        return [dict(r) for r in self.db.execute(q + " ORDER BY p.id", args)]

    def label_counts(self) -> dict[str, dict[str, int]]:
        out = {s: dict.fromkeys(self.classes, 0) for s in SOURCES}
        for r in self.db.execute("SELECT source, label, COUNT(*) FROM current_labels GROUP BY source, label"):
            out[r[0]][r[1]] = r[2]
        return out

    # --- ground truth (synthetic world) ---------------------------------------------------------------
    def set_ground_truth(self, mapping: dict[str, str | None]) -> int:
        """Known true class per proposal (None = background / no object): used for propagation precision."""
        for lab in mapping.values():
            if lab is not None:
                self.check_class(lab)
        self.check_ids(list(mapping))
        with self.write() as db:
            db.executemany(
                "INSERT INTO ground_truth(proposal_id, label) VALUES(?, ?) "
                "ON CONFLICT(proposal_id) DO UPDATE SET label=excluded.label",
                list(mapping.items()),
            )
        return len(mapping)

    def ground_truth(self) -> dict[str, str | None]:
        return {r[0]: r[1] for r in self.db.execute("SELECT proposal_id, label FROM ground_truth")}

    # --- GP runs ------------------------------------------------------------------------------------
    def record_gp_run(
        self,
        run_id: str,
        gp_model_id: str,
        feature_model: str,
        tau: float,
        policy: str,
        n_train: int,
        decisions: Sequence[tuple],
        report: dict[str, Any],
        event_id: str | None,
    ) -> None:
        """decisions: (proposal_id, label, confidence, top, runner_up, runner_up_conf, n_passing, reason, entropy)."""
        with self.write() as db:
            db.execute(
                "INSERT INTO gp_runs(run_id, stamp, gp_model_id, feature_model, tau, policy, n_train, event_id, report) "
                "VALUES(?,?,?,?,?,?,?,?,?)",
                (
                    run_id,
                    time.time(),
                    gp_model_id,
                    feature_model,
                    tau,
                    policy,
                    n_train,
                    event_id,
                    json.dumps(report),
                ),
            )
            db.executemany(
                "INSERT INTO gp_decisions(run_id, proposal_id, label, confidence, top, runner_up, runner_up_confidence, "
                "n_passing, reason, entropy, gp_model_id) VALUES(?,?,?,?,?,?,?,?,?,?,?)",
                [(run_id, *d, gp_model_id) for d in decisions],
            )
            db.execute(
                "INSERT INTO meta(key, value) VALUES('last_gp_run', ?) "
                "ON CONFLICT(key) DO UPDATE SET value=excluded.value",
                (run_id,),
            )

    _CANDIDATE = "(c.label IS NULL OR c.source = 'gp')"  # no label from a person

    def by_entropy(self, n: int, video: str | None = None) -> list[dict[str, Any]]:
        """The n proposals without a person's label with the highest GP entropy in the last run (SQL-sorted)."""
        run_id = self.get_meta("last_gp_run")
        if run_id is None:
            return []
        q = (
            "SELECT p.id AS id, p.proposal_id AS proposal_id, d.entropy AS entropy, d.top AS top, "
            "d.confidence AS confidence FROM gp_decisions d JOIN proposals p ON p.proposal_id = d.proposal_id "
            "LEFT JOIN current_labels c ON c.proposal_id = p.proposal_id WHERE d.run_id = ? AND "
            + self._CANDIDATE
        )
        args: list[Any] = [run_id]
        if video:
            q += " AND p.video = ?"
            args.append(video)
        return [dict(r) for r in self.db.execute(q + " ORDER BY d.entropy DESC LIMIT ?", (*args, int(n)))]

    def candidates_without_decision(self, video: str | None = None) -> list[ProposalRecord]:
        """Proposals without a person's label that the last propagation did not see (newer, or no features)."""
        run_id = self.get_meta("last_gp_run") or ""
        q = (
            self._SELECT + " WHERE " + self._CANDIDATE + " AND NOT EXISTS (SELECT 1 FROM gp_decisions d "
            "WHERE d.run_id = ? AND d.proposal_id = p.proposal_id)"
        )
        args: list[Any] = [run_id]
        if video:
            q += " AND p.video = ?"
            args.append(video)
        return [self._record(r) for r in self.db.execute(q + " ORDER BY p.id", args)]

    def last_gp_run(self) -> dict[str, Any] | None:
        run_id = self.get_meta("last_gp_run")
        if run_id is None:
            return None
        r = self.db.execute("SELECT * FROM gp_runs WHERE run_id=?", (run_id,)).fetchone()
        d = dict(r)
        d["report"] = json.loads(d["report"])
        return d

    def gp_decisions(
        self, run_id: str | None = None, ids: Sequence[str] | None = None
    ) -> dict[str, dict[str, Any]]:
        """Decisions of a propagation run (default: the last), optionally only of some proposals."""
        run_id = run_id or self.get_meta("last_gp_run")
        if run_id is None:
            return {}
        if ids is None:
            rows = self.db.execute("SELECT * FROM gp_decisions WHERE run_id=?", (run_id,))
            return {r["proposal_id"]: dict(r) for r in rows}
        out: dict[str, dict[str, Any]] = {}
        for i in range(0, len(ids), 500):
            part = list(ids[i : i + 500])
            q = f"SELECT * FROM gp_decisions WHERE run_id=? AND proposal_id IN ({','.join('?' * len(part))})"
            out.update({r["proposal_id"]: dict(r) for r in self.db.execute(q, [run_id, *part])})
        return out
