"""Label history: one *event* (manual | gp | import, user, stamp) labels one or many proposals.

``current_labels`` is the materialised latest non-undone entry per proposal, kept in the same transaction.
``undo`` marks an event undone and recomputes the current label of the proposals it touched.
"""

from __future__ import annotations

import sqlite3
import time
import uuid
from collections.abc import Sequence
from typing import Any

from services.labeler.store.base import SOURCES, LabelerError, LabelSource
from services.labeler.store.proposals import ProposalTables


class LabelTables(ProposalTables):
    """label_events, label_history and current_labels."""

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
