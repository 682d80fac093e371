"""The labeler's durable job queue: claim, heartbeat, complete, fail (trainer -> labeler).

Keys ``keys.job_queue(verb)``; request `JobClaim` | `JobHeartbeat` | `JobComplete` | `JobFail`, reply
`JobReply` (the job after the change, with its samples only on claim). A claim whose lease runs out (the
trainer died) puts the job back in the queue; the old trainer's heartbeat is then refused, which is how it
learns that it lost the job. The claim's reply alone carries a secret lease token; heartbeat, complete and
fail must present it (`JobQueueClient` does), so nobody but the claimant can complete or fail its job.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from common.bus import Bus, Request
from common.codec import Codec
from common.messages import (
    JobClaim,
    JobComplete,
    JobFail,
    JobHeartbeat,
    JobReply,
    Message,
    ModelInfo,
    TrainJob,
)
from common.protocols.base import call, handler, refuse_with

VERBS: dict[str, type[Message]] = {
    "claim": JobClaim,
    "heartbeat": JobHeartbeat,
    "complete": JobComplete,
    "fail": JobFail,
}
ERROR_CHARS = 1000  # a failure's error text is cut to this on the wire


class JobQueueClient:
    """A trainer's side of the queue. Raises `Refused` (a `BusError`) when the labeler says no.

    The claim's reply carries a secret lease token; the client keeps it per job and sends it with every
    heartbeat, complete and fail, so only the claimant can act on its job (`leases`)."""

    def __init__(self, bus: Bus, trainer_id: str, timeout: float | None = None):
        self.bus, self.trainer_id, self.timeout = bus, trainer_id, timeout
        self.leases: dict[str, str] = {}

    def _call(self, verb: str, msg: Message) -> JobReply:
        return call(self.bus, self.bus.keys.job_queue(verb), msg, JobReply, self.timeout)

    def claim(self, lease_s: float | None = None) -> TrainJob | None:
        """The claimed job, None when nothing is queued."""
        rep = self._call("claim", JobClaim(trainer=self.trainer_id, lease_s=lease_s))
        if rep.job is not None:
            self.leases[rep.job.job_id] = rep.lease
        return rep.job

    def heartbeat(self, job_id: str, lease_s: float | None = None) -> TrainJob | None:
        lease = self.leases.get(job_id, "")
        msg = JobHeartbeat(job_id=job_id, trainer=self.trainer_id, lease_s=lease_s, lease=lease)
        return self._call("heartbeat", msg).job

    def complete(self, job_id: str, model: str, record: ModelInfo | None = None) -> TrainJob | None:
        """`record`: the produced model's signed registry record (a labeler that checks signatures needs it)."""
        msg = JobComplete(
            job_id=job_id,
            trainer=self.trainer_id,
            model=model,
            lease=self.leases.get(job_id, ""),
            record=record,
        )
        job = self._call("complete", msg).job
        self.leases.pop(job_id, None)  # kept while refused: the holder may try again
        return job

    def fail(self, job_id: str, error: str, requeue: bool = False) -> TrainJob | None:
        lease = self.leases.get(job_id, "")
        msg = JobFail(
            job_id=job_id, trainer=self.trainer_id, error=error[:ERROR_CHARS], requeue=requeue, lease=lease
        )
        job = self._call("fail", msg).job
        self.leases.pop(job_id, None)
        return job


@dataclass
class JobQueueHandlers:
    """What the serving side plugs in: one function per verb, each returning the job after the change
    (claim: the job and its lease token, which only the claim's reply carries)."""

    claim: Callable[[JobClaim], tuple[TrainJob | None, str]]
    heartbeat: Callable[[JobHeartbeat], TrainJob]
    complete: Callable[[JobComplete], TrainJob]
    fail: Callable[[JobFail], TrainJob]


def _reply(out: TrainJob | tuple[TrainJob | None, str] | None, verb: str) -> JobReply:
    job, lease = out if isinstance(out, tuple) else (out, "")
    if job is None:
        return JobReply(detail="no job")
    if verb != "claim":  # the samples are what the claimant needs once; a heartbeat must stay small
        job = job.model_copy(update={"samples": []})
    return JobReply(detail=job.state, job=job, lease=lease)


def server(
    codec: Codec,
    fns: JobQueueHandlers,
    errors: tuple[type[BaseException], ...] = (ValueError,),
    on_refused: Callable[[str], None] | None = None,
) -> dict[str, Callable[[Request], JobReply]]:
    """{verb: Bus.serve handler}; serve each on ``keys.job_queue(verb)``."""
    out = {}
    for verb, typ in VERBS.items():
        fn = getattr(fns, verb)
        out[verb] = handler(
            codec,
            typ,
            lambda m, fn=fn, verb=verb: _reply(fn(m), verb),
            refuse_with(JobReply),
            errors,
            on_refused,
        )
    return out
