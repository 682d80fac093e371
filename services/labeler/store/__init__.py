"""The proposal store: SQLite (WAL) for metadata and label history, content-addressed files for blobs.

Layout of a store folder::

    labeler.db          SQLite in WAL mode: proposals, label events + history, current labels, GP runs and
                        decisions, ground truth, the train-job queue (queue.py), meta
    blobs/ab/abcdef...  content-addressed blobs (sha256 of the bytes): RGB crop (PNG), depth crop (16-bit PNG),
                        mask (msgpack RLE), optional point sample (.npy bytes)
    features/           the feature store (features.py)
    gp/                 fitted GP models (propagation_run.py)

One job per module: ``schema`` (the SQL and how a connection is opened), ``db`` (connections, transactions,
meta), ``blobs`` (content-addressed files), ``codecs`` (arrays <-> blob bytes: import them from there), ``proposals`` (ingest and
queries), ``labels`` (label events, history, undo), ``groundtruth`` (known true classes), ``gpruns``
(propagation runs and decisions). `ProposalStore` is them all on one database.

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

from services.labeler.store.base import SOURCES, Durability, LabelerError, LabelSource
from services.labeler.store.blobs import BlobStore
from services.labeler.store.gpruns import GPRunTables
from services.labeler.store.groundtruth import GroundTruthTable
from services.labeler.store.labels import LabelTables
from services.labeler.store.proposals import IngestResult, ProposalRecord
from services.labeler.store.schema import BUSY_TIMEOUT_MS, DB_NAME, SCHEMA


class ProposalStore(LabelTables, GroundTruthTable, GPRunTables):
    """The whole store on one folder: proposals, labels, ground truth and GP runs (see the modules).

    Thread-safe: one SQLite connection per thread; writes are serialised by a lock (and SQLite's own)."""


__all__ = [
    "BUSY_TIMEOUT_MS",
    "DB_NAME",
    "SCHEMA",
    "SOURCES",
    "BlobStore",
    "Durability",
    "IngestResult",
    "LabelSource",
    "LabelerError",
    "ProposalRecord",
    "ProposalStore",
]
