"""The SQLite schema of ``labeler.db`` and how a connection to it is opened.

Schema version 1 (``meta.schema``); there are no migrations yet: a change to a table below needs a new version
and a step that upgrades an existing store. The train-job queue's table is queue.py's (``QUEUE_DDL``) and lives
in the same database.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from services.labeler.store.base import Durability

DB_NAME = "labeler.db"
SCHEMA = 1
BUSY_TIMEOUT_MS = 30_000  # several processes (CLI beside a running node) may write the same store

DDL = """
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
-- proposals whose features failed (a poison crop): attempts so far; failed = 1 once they are given up on
CREATE TABLE IF NOT EXISTS feature_failures (
    proposal_id TEXT PRIMARY KEY, attempts INTEGER NOT NULL, failed INTEGER NOT NULL, reason TEXT NOT NULL,
    stamp REAL NOT NULL
);
"""


def connect(path: Path, durability: Durability) -> sqlite3.Connection:
    """One connection in autocommit mode (transactions are explicit), WAL, fsync per the durability policy."""
    conn = sqlite3.connect(
        path,
        timeout=BUSY_TIMEOUT_MS / 1000,
        isolation_level=None,
        check_same_thread=False,
    )
    conn.row_factory = sqlite3.Row
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute(f"PRAGMA synchronous={'FULL' if durability == 'full' else 'NORMAL'}")
    conn.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
    conn.execute("PRAGMA foreign_keys=ON")
    return conn


def create_tables(conn: sqlite3.Connection) -> None:
    """Every table and index, where missing (a no-op on an existing store)."""
    from services.labeler.queue import QUEUE_DDL  # the job queue lives in the same database

    conn.executescript(DDL)
    conn.executescript(QUEUE_DDL)
