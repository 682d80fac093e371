"""GP propagation runs: one gp_runs row per run (settings + report) and one gp_decisions row per proposal it
decided, assigned or not; the active-learning queries (entropy order, proposals no run has seen) read them."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

from services.labeler.store.proposals import ProposalRecord, ProposalTables


class GPRunTables(ProposalTables):
    """gp_runs and gp_decisions; meta ``last_gp_run`` names the latest run."""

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
