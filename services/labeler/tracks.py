"""Camera poses of ingested frames, and the object tracks of the stored proposals (common/tracks.py).

A ProposalSet carries its frame's camera-to-world pose (the bridge publishes it; the segmenter passes it on).
The proposal store keeps camera-frame centroids only, so the poses live beside it in ``poses.db`` (one row per
frame: camera, video, seq), written at ingest. `proposal_tracks` takes every stored proposal's centroid to the
world frame and links them into tracks; proposals of frames without a pose are tracks of their own.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.messages import ProposalSet
from common.tracks import DEFAULT_RADIUS_M, link_tracks, world_points

POSES_DB = "poses.db"


class PoseStore:
    """(camera_id, video, seq) -> 4x4 camera-to-world pose; thread-safe, one connection per thread."""

    def __init__(self, root: str | Path):
        self.path = Path(root) / POSES_DB
        self._local = threading.local()
        self._conns: list[sqlite3.Connection] = []
        self._lock = threading.Lock()
        self.db.execute(
            "CREATE TABLE IF NOT EXISTS poses (camera_id TEXT NOT NULL, video TEXT NOT NULL, seq INTEGER NOT NULL,"
            " pose TEXT NOT NULL, PRIMARY KEY (camera_id, video, seq))"
        )

    @property
    def db(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=30.0, check_same_thread=False, isolation_level=None)
            conn.execute("PRAGMA journal_mode=WAL")
            self._local.conn = conn
            self._conns.append(conn)
        return conn

    def add(self, psets: Sequence[ProposalSet]) -> int:
        """Record the pose of every set that has one and a valid 4x4 shape; returns how many were given."""
        rows = []
        for ps in psets:
            if ps.pose is None or not ps.proposals:
                continue
            T = np.asarray(ps.pose, np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                continue  # a malformed pose only costs that frame its tracks
            rows.append((ps.camera_id, ps.video, int(ps.seq), json.dumps(T.tolist())))
        if rows:
            with self._lock:
                self.db.executemany("INSERT OR IGNORE INTO poses VALUES (?, ?, ?, ?)", rows)
        return len(rows)

    def poses(self) -> dict[tuple[str, str, int], np.ndarray]:
        return {
            (c, v, int(s)): np.asarray(json.loads(p), np.float64)
            for c, v, s, p in self.db.execute("SELECT camera_id, video, seq, pose FROM poses")
        }

    def close(self) -> None:
        for c in self._conns:
            with contextlib.suppress(Exception):
                c.close()
        self._conns.clear()
        self._local = threading.local()


def proposal_tracks(store, poses: PoseStore, radius: float = DEFAULT_RADIUS_M) -> tuple[dict[str, int], int]:
    """{proposal_id: track id} of every stored proposal (store: services.labeler.store.ProposalStore), and how
    many of them had a camera pose."""
    recs = store.query()
    if not recs:
        return {}, 0
    known = poses.poses()
    nan = np.full((4, 4), np.nan)
    T = np.stack([known.get((r.camera_id, r.video, int(r.seq)), nan) for r in recs])
    world = world_points(np.array([r.centroid for r in recs], np.float64), T)
    # the camera is part of the video's identity: two cameras may record videos of the same name
    vids = np.array([f"{r.camera_id}/{r.video}" for r in recs])
    t = link_tracks(vids, np.array([r.seq for r in recs]), world, radius)
    n_pose = int(np.isfinite(world).all(1).sum())
    return {r.proposal_id: int(k) for r, k in zip(recs, t, strict=True)}, n_pose


def decision_probs_for(
    store,
    poses: PoseStore,
    P: np.ndarray,
    target_ids: Sequence[str],
    P_train: np.ndarray,
    y: np.ndarray,
    train_ids: Sequence[str],
    allowed: np.ndarray | None,
    rule: str = "exclusive",
    tracks: bool = True,
    radius: float = DEFAULT_RADIUS_M,
    track_of: tuple[dict[str, int], int] | None = None,
) -> tuple[np.ndarray, dict[str, Any] | None]:
    """The probabilities the labeler thresholds at tau for the target proposals (propagation.decision_probs):
    the multi-class rule, then with ``tracks`` the mean along each object track, where a track holding
    people's labels (train_ids, y: the GP's training set) takes their category. Returns them and a summary of
    the tracks (None without). `track_of`: proposal_tracks' answer when the caller has it already."""
    from services.labeler.propagation import decision_probs

    if not tracks:
        return decision_probs(P, rule, allowed), None  # type: ignore[arg-type]
    track_of, n_pose = track_of if track_of is not None else proposal_tracks(store, poses, radius)
    Pd, n = tracked_decision_probs(track_of, P, target_ids, P_train, y, train_ids, allowed, rule)
    total = len(target_ids) + len(train_ids)
    info = {"n_tracks": n, "mean_size": round(total / max(1, n), 2), "radius_m": radius}
    info["stored_with_pose"] = n_pose
    return Pd, info


def track_ids(track_of: dict[str, int], ids: Sequence[str]) -> np.ndarray:
    """(N,) track id of each proposal id; one not in the listing (stored meanwhile) is a track of its own."""
    t = np.array([track_of.get(pid, -1) for pid in ids], np.int64)
    lone = t < 0
    t[lone] = t.max(initial=-1) + 1 + np.arange(int(lone.sum()))
    return t


def tracked_decision_probs(
    track_of: dict[str, int],
    P: np.ndarray,
    target_ids: Sequence[str],
    P_train: np.ndarray,
    y: np.ndarray,
    train_ids: Sequence[str],
    allowed: np.ndarray | None,
    rule: str = "exclusive",
) -> tuple[np.ndarray, int]:
    """decision_probs with one decision per track ({proposal_id: track id}): the training examples ride
    along as anchors of their tracks. Returns the target rows' probabilities and the number of tracks."""
    from services.labeler.propagation import decision_probs

    t = track_ids(track_of, list(target_ids) + list(train_ids))
    anchors = np.concatenate([np.full(len(target_ids), -1, np.int64), np.asarray(y, np.int64)])
    A = None if allowed is None else np.vstack([allowed, np.ones((len(train_ids), P.shape[1]), bool)])
    Pd = decision_probs(np.vstack([P, P_train]), rule, A, t, anchors)  # type: ignore[arg-type]
    return Pd[: len(target_ids)], len(np.unique(t)) if len(t) else 0
