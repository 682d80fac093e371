"""The durable retraining queue: TrainJobs in the labeler's SQLite database, claimed by trainers with a lease.

States: ``queued -> claimed -> done | failed``. A claim sets ``claimed_by`` and ``lease_until = now + lease_s``;
the trainer heartbeats to extend it. A claimed job whose lease ran out (its trainer died) is claimable again
and goes to the next trainer that asks; the old trainer's heartbeat/complete then fails with a clear error
(it lost the job). ``complete`` records the model version produced; ``fail`` records the error and either
ends the job or puts it back in the queue (``requeue=True``).

Only the claimant acts on its job: a claim draws a secret lease token (`claim_leased`), which the claim's reply
gives the claimant alone (TrainJob messages never carry it). Requests from the bus must present it with every
heartbeat, complete and fail (``lease=``); a name alone is not enough, since anyone can type a trainer's name.
In-process callers (tests, the local CLI) pass ``lease=None`` and are checked by name only.

A job is an immutable snapshot: its samples (proposal id, label, source, confidence) and settings are
written once at enqueue; only the state fields change afterwards. Every state change is one committed
SQLite transaction, so an acknowledged claim/complete survives a crash of the labeler.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from common.messages import TrainJob, TrainSample

if TYPE_CHECKING:
    from services.labeler.store import ProposalStore

DEFAULT_LEASE_S = 60.0  # a trainer that misses heartbeats for this long loses its job
MAX_ATTEMPTS = 5  # claims of one job before it is failed for good

QUEUE_DDL = """
CREATE TABLE IF NOT EXISTS train_jobs (
    job_id TEXT PRIMARY KEY, created REAL NOT NULL, snapshot_id TEXT NOT NULL, job TEXT NOT NULL,
    state TEXT NOT NULL, claimed_by TEXT, lease_until REAL, attempts INTEGER NOT NULL DEFAULT 0,
    result_model TEXT, error TEXT NOT NULL DEFAULT '', updated REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS train_jobs_state ON train_jobs(state, created);
"""


class QueueError(ValueError):
    """A queue operation that cannot be done (unknown job, not the claimant, lease lost...)."""


def snapshot_id(samples: Sequence[TrainSample], classes: Sequence[str], eta: float) -> str:
    h = hashlib.sha256(json.dumps([list(classes), eta]).encode())
    for s in sorted(samples, key=lambda s: s.proposal_id):
        h.update(f"{s.proposal_id}\0{s.label}\0{s.source}\0{s.confidence}\n".encode())
    return "snap-" + h.hexdigest()[:16]


class JobQueue:
    def __init__(self, store: ProposalStore, lease_s: float = DEFAULT_LEASE_S, clock=time.time):
        if lease_s <= 0:
            raise QueueError(f"lease_s: must be > 0, got {lease_s}")
        self.store, self.lease_s, self.clock = store, float(lease_s), clock
        cols = {r["name"] for r in store.db.execute("PRAGMA table_info(train_jobs)")}
        if "lease_token" not in cols:  # stores made before lease tokens
            with store.write() as db:
                db.execute("ALTER TABLE train_jobs ADD COLUMN lease_token TEXT")

    def _row_to_job(self, r: Any) -> TrainJob:
        job = TrainJob.model_validate_json(r["job"])
        job.state = r["state"]
        job.claimed_by = r["claimed_by"]
        job.lease_until = r["lease_until"]
        job.result_model = r["result_model"]
        job.error = r["error"]
        return job

    def enqueue(self, job: TrainJob) -> TrainJob:
        if not job.samples:
            raise QueueError("enqueue: the job has no samples (label something first)")
        for s in job.samples:
            if s.label not in job.classes:
                raise QueueError(
                    f"enqueue: sample {s.proposal_id!r} has label {s.label!r} not in the job's classes"
                )
        job = job.model_copy(
            update={"state": "queued", "claimed_by": None, "lease_until": None, "result_model": None}
        )
        if not job.snapshot_id:
            job.snapshot_id = snapshot_id(job.samples, job.classes, job.eta)
        now = self.clock()
        with self.store.write() as db:
            db.execute(
                "INSERT OR IGNORE INTO train_jobs(job_id, created, snapshot_id, job, state, updated) VALUES(?,?,?,?,?,?)",
                (job.job_id, job.created, job.snapshot_id, job.model_dump_json(), "queued", now),
            )
        return self.get(job.job_id)

    def get(self, job_id: str) -> TrainJob:
        r = self.store.db.execute("SELECT * FROM train_jobs WHERE job_id=?", (job_id,)).fetchone()
        if r is None:
            raise QueueError(f"job_id: unknown job {job_id!r}")
        return self._row_to_job(r)

    def list(self, state: str | None = None, limit: int = 100) -> list[dict[str, Any]]:
        """Job summaries (without the samples), newest first."""
        q = (
            "SELECT job_id, created, snapshot_id, state, claimed_by, lease_until, attempts, result_model, error, "
            "json_array_length(job, '$.samples') AS n_samples, json_extract(job, '$.eta') AS eta, "
            "json_extract(job, '$.preset') AS preset, json_extract(job, '$.arch') AS arch FROM train_jobs"
        )
        args: list[Any] = []
        if state is not None:
            q += " WHERE state=?"
            args.append(state)
        return [
            dict(r) for r in self.store.db.execute(q + " ORDER BY created DESC LIMIT ?", (*args, int(limit)))
        ]

    def claim(self, trainer: str, lease_s: float | None = None) -> TrainJob | None:
        """The oldest queued job, or one whose lease expired; None when there is nothing to do."""
        return self.claim_leased(trainer, lease_s)[0]

    def claim_leased(self, trainer: str, lease_s: float | None = None) -> tuple[TrainJob | None, str]:
        """`claim`, with the lease token that heartbeat/complete/fail from the bus must present."""
        if not trainer:
            raise QueueError("trainer: a claim needs the trainer's name")
        lease = float(lease_s or self.lease_s)
        now = self.clock()
        with self.store.write() as db:
            r = db.execute(
                "SELECT * FROM train_jobs WHERE state='queued' OR (state='claimed' AND lease_until < ?) "
                "ORDER BY created, job_id LIMIT 1",
                (now,),
            ).fetchone()
            if r is None:
                return None, ""
            if r["attempts"] >= MAX_ATTEMPTS:
                db.execute(
                    "UPDATE train_jobs SET state='failed', error=?, updated=? WHERE job_id=?",
                    (f"gave up after {r['attempts']} claims whose leases expired", now, r["job_id"]),
                )
                return None, ""
            token = secrets.token_urlsafe(24)
            db.execute(
                "UPDATE train_jobs SET state='claimed', claimed_by=?, lease_until=?, attempts=attempts+1, updated=?, "
                "lease_token=? WHERE job_id=?",
                (trainer, now + lease, now, token, r["job_id"]),
            )
        return self.get(r["job_id"]), token

    def _owned(self, db: Any, job_id: str, trainer: str, lease: str | None = None) -> Any:
        r = db.execute("SELECT * FROM train_jobs WHERE job_id=?", (job_id,)).fetchone()
        if r is None:
            raise QueueError(f"job_id: unknown job {job_id!r}")
        if r["state"] != "claimed":
            raise QueueError(f"job {job_id}: is {r['state']}, not claimed")
        if r["claimed_by"] != trainer:
            raise QueueError(
                f"job {job_id}: claimed by {r['claimed_by']!r}, not {trainer!r} (your lease expired)"
            )
        held = r["lease_token"] or ""
        if lease is not None and held and not hmac.compare_digest(lease, held):
            raise QueueError(
                f"job {job_id}: lease: the token does not match the claim's (not the lease holder)"
            )
        return r

    def heartbeat(
        self, job_id: str, trainer: str, lease_s: float | None = None, lease: str | None = None
    ) -> TrainJob:
        now = self.clock()
        with self.store.write() as db:
            # a lease that ran out while nobody else claimed the job is simply renewed: its trainer is alive
            self._owned(db, job_id, trainer, lease)
            db.execute(
                "UPDATE train_jobs SET lease_until=?, updated=? WHERE job_id=?",
                (now + float(lease_s or self.lease_s), now, job_id),
            )
        return self.get(job_id)

    def complete(self, job_id: str, trainer: str, result_model: str, lease: str | None = None) -> TrainJob:
        if not result_model:
            raise QueueError("result_model: a completed job must name the model version it produced")
        now = self.clock()
        with self.store.write() as db:
            self._owned(db, job_id, trainer, lease)
            db.execute(
                "UPDATE train_jobs SET state='done', result_model=?, lease_until=NULL, lease_token=NULL, updated=? "
                "WHERE job_id=?",
                (result_model, now, job_id),
            )
        return self.get(job_id)

    def fail(
        self, job_id: str, trainer: str, error: str, requeue: bool = False, lease: str | None = None
    ) -> TrainJob:
        now = self.clock()
        with self.store.write() as db:
            self._owned(db, job_id, trainer, lease)
            db.execute(
                "UPDATE train_jobs SET state=?, error=?, claimed_by=?, lease_until=NULL, lease_token=NULL, updated=? "
                "WHERE job_id=?",
                (
                    "queued" if requeue else "failed",
                    str(error)[:2000],
                    None if requeue else trainer,
                    now,
                    job_id,
                ),
            )
        return self.get(job_id)
