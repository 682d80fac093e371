"""The durable train-job queue: snapshot, claim with a lease, heartbeat, expiry re-hands the job, complete/fail."""

from __future__ import annotations

import pytest

from services.labeler.core import Labeler
from services.labeler.queue import MAX_ATTEMPTS, JobQueue, QueueError
from services.labeler.store import LabelerError, ProposalStore
from synth.proposals import fake_proposal_set


class Clock:
    def __init__(self) -> None:
        self.t = 1_000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def labeled(tmp_path):
    lab = Labeler(tmp_path)
    ids = lab.store.ingest(fake_proposal_set(0, n=6)[0]).new
    lab.label(ids[:3], "cans")
    lab.store.label(ids[3:5], "gloves", source="gp", confidence=0.9, gp_model_id="gpc-1")
    yield lab, ids
    lab.close()


def test_enqueue_snapshot_is_immutable(labeled):
    lab, ids = labeled
    job = lab.enqueue_job(eta=0.5)
    assert job.state == "queued" and job.eta == 0.5 and len(job.samples) == 5
    src = {s.proposal_id: (s.label, s.source, s.confidence) for s in job.samples}
    assert src[ids[0]] == ("cans", "manual", None) and src[ids[3]] == ("gloves", "gp", pytest.approx(0.9))
    lab.label([ids[0]], "chains")  # later labels do not change a queued job
    again = lab.queue.get(job.job_id)
    assert {s.proposal_id: s.label for s in again.samples}[ids[0]] == "cans"
    assert again.snapshot_id == job.snapshot_id
    assert lab.enqueue_job(eta=0.5).snapshot_id != job.snapshot_id


def test_lease_expiry_hands_the_job_out_again(tmp_path):
    clock = Clock()
    lab = Labeler(tmp_path)
    ids = lab.store.ingest(fake_proposal_set(0, n=2)[0]).new
    lab.label(ids, "cans")
    q = JobQueue(lab.store, lease_s=30, clock=clock)
    job = lab.enqueue_job()
    got = q.claim("trainer-a")
    assert got.job_id == job.job_id and got.state == "claimed" and got.claimed_by == "trainer-a"
    assert q.claim("trainer-b") is None  # leased
    clock.t += 20
    q.heartbeat(job.job_id, "trainer-a")  # extends to t + 30
    clock.t += 20
    assert q.claim("trainer-b") is None
    clock.t += 11  # trainer-a stopped heartbeating: the lease runs out
    again = q.claim("trainer-b")
    assert again.job_id == job.job_id and again.claimed_by == "trainer-b"
    with pytest.raises(QueueError, match="claimed by 'trainer-b', not 'trainer-a'"):
        q.heartbeat(job.job_id, "trainer-a")
    with pytest.raises(QueueError, match="not 'trainer-a'"):
        q.complete(job.job_id, "trainer-a", "m-1")
    done = q.complete(job.job_id, "trainer-b", "model-v7")
    assert done.state == "done" and done.result_model == "model-v7"
    assert q.claim("trainer-c") is None
    assert lab.queue.list()[0]["attempts"] == 2
    lab.close()


def test_queue_survives_reopen_and_fail_requeue(tmp_path):
    lab = Labeler(tmp_path)
    ids = lab.store.ingest(fake_proposal_set(0, n=2)[0]).new
    lab.label(ids, "cans")
    j1 = lab.enqueue_job()
    j2 = lab.enqueue_job(eta=0.2)
    assert lab.queue.claim("t").job_id == j1.job_id  # oldest first
    lab.close()
    store = ProposalStore(tmp_path)  # the labeler restarted: the claim is still there
    q = JobQueue(store)
    assert q.get(j1.job_id).state == "claimed"
    failed = q.fail(j1.job_id, "t", "CUDA out of memory", requeue=True)
    assert failed.state == "queued" and failed.error == "CUDA out of memory"
    assert q.claim("u").job_id == j1.job_id
    assert q.fail(j1.job_id, "u", "bad data").state == "failed"
    assert q.claim("u").job_id == j2.job_id
    with pytest.raises(QueueError, match="is done|is failed"):
        q.complete(j1.job_id, "u", "m")
    with pytest.raises(QueueError, match="unknown job 'nope'"):
        q.heartbeat("nope", "u")
    with pytest.raises(QueueError, match="must name the model"):
        q.complete(j2.job_id, "u", "")
    store.close()


def test_a_job_whose_trainers_keep_dying_is_failed(tmp_path):
    clock = Clock()
    lab = Labeler(tmp_path)
    ids = lab.store.ingest(fake_proposal_set(0, n=2)[0]).new
    lab.label(ids, "cans")
    q = JobQueue(lab.store, lease_s=1, clock=clock)
    job = lab.enqueue_job()
    for i in range(MAX_ATTEMPTS):
        assert q.claim(f"t{i}").job_id == job.job_id
        clock.t += 2
    assert q.claim("last") is None
    assert q.get(job.job_id).state == "failed" and "gave up" in q.get(job.job_id).error
    lab.close()


def test_enqueue_bad_input(tmp_path):
    lab = Labeler(tmp_path)
    with pytest.raises(LabelerError, match="nothing is labelled"):
        lab.enqueue_job()
    ids = lab.store.ingest(fake_proposal_set(0, n=1)[0]).new
    lab.label(ids, "cans")
    with pytest.raises(LabelerError, match="eta: must be in"):
        lab.enqueue_job(eta=2.0)
    with pytest.raises(LabelerError, match="arch"):
        lab.enqueue_job(arch="resnet")
    with pytest.raises(QueueError, match="trainer"):
        lab.queue.claim("")
    lab.close()


def test_only_the_lease_token_holder_acts_on_a_job(tmp_path):
    """A claim draws a fresh secret token; a request with the holder's name but another (or no) token is
    refused, and a re-claim after expiry makes the old token worthless."""
    clock = Clock()
    lab = Labeler(tmp_path)
    ids = lab.store.ingest(fake_proposal_set(0, n=2)[0]).new
    lab.label(ids, "cans")
    q = JobQueue(lab.store, lease_s=30, clock=clock)
    job = lab.enqueue_job()
    got, token = q.claim_leased("trainer-a")
    assert got.job_id == job.job_id and len(token) >= 24
    assert "token" not in got.model_dump_json()  # TrainJob messages never carry it
    for lease in ("", "guess"):
        with pytest.raises(QueueError, match="not the lease holder"):
            q.complete(job.job_id, "trainer-a", "v9999", lease=lease)
        with pytest.raises(QueueError, match="not the lease holder"):
            q.fail(job.job_id, "trainer-a", "x", lease=lease)
    q.heartbeat(job.job_id, "trainer-a", lease=token)
    clock.t += 31
    again, token_b = q.claim_leased("trainer-a")  # the same name claims again after expiry: a new token
    assert again.job_id == job.job_id and token_b != token
    with pytest.raises(QueueError, match="not the lease holder"):
        q.heartbeat(job.job_id, "trainer-a", lease=token)
    assert q.complete(job.job_id, "trainer-a", "v0002", lease=token_b).state == "done"
    lab.close()
