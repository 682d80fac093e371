"""The proposals table and its blobs: ingest (idempotent, group commit), reading, filtered queries, the
videos' capture declarations, and blob garbage collection.

Idempotent on re-delivery: a proposal whose ``proposal_id`` is already stored is skipped (first copy wins).
Blobs are durable before the rows that point at them commit, so a crash can leave an orphan blob (`gc_blobs`
removes them), never a row pointing at a missing blob.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.messages import Proposal, ProposalSet, RLEMask
from services.labeler.store.base import SOURCES, LabelerError
from services.labeler.store.codecs import (
    decode_depth,
    decode_mask,
    decode_points,
    decode_rgb,
    encode_depth,
    encode_mask,
    encode_points,
    encode_rgb,
)
from services.labeler.store.db import StoreDB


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


class ProposalTables(StoreDB):
    """Proposals: one row each (``id`` is the feature store's row + 1), crops and mask in blobs."""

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

    # --- feature failures (a poison proposal gets a bounded number of tries) ------------------------------
    def note_feature_failure(self, proposal_id: str, reason: str, max_attempts: int) -> bool:
        """One more failed feature attempt; True when that was the last one (recorded as failed for good)."""
        with self.write() as db:
            row = db.execute(
                "SELECT attempts FROM feature_failures WHERE proposal_id=?", (proposal_id,)
            ).fetchone()
            attempts = (row["attempts"] if row else 0) + 1
            db.execute(
                "INSERT OR REPLACE INTO feature_failures(proposal_id, attempts, failed, reason, stamp) "
                "VALUES(?,?,?,?,?)",
                (proposal_id, attempts, int(attempts >= max_attempts), reason[:500], time.time()),
            )
        return attempts >= max_attempts

    def feature_failed(self, ids: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """Proposals given up on (features failed too often): id, attempts, the last reason, when."""
        rows = self.db.execute("SELECT * FROM feature_failures WHERE failed=1 ORDER BY stamp").fetchall()
        want = None if ids is None else set(ids)
        return [dict(r) for r in rows if want is None or r["proposal_id"] in want]

    def _known(self, ids: Sequence[str]) -> set[str]:
        out: set[str] = set()
        for i in range(0, len(ids), 500):
            part = ids[i : i + 500]
            q = f"SELECT proposal_id FROM proposals WHERE proposal_id IN ({','.join('?' * len(part))})"
            out.update(r[0] for r in self.db.execute(q, part))
        return out

    def check_ids(self, ids: Sequence[str]) -> None:
        if not ids:
            raise LabelerError("proposal_ids: empty list")
        known = self._known(list(ids))
        missing = [i for i in ids if i not in known]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise LabelerError(f"proposal_id: unknown proposal {missing[0]!r}{more}")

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

    # --- capture declarations (the paper's controlled capture) -----------------------------------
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

    # --- blobs ------------------------------------------------------------------------------------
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
