"""Every Zenoh key expression weaksight uses, under one configurable prefix (default ``weaksight``).

The table in docs/PROTOCOL.md lists them with their message types and delivery semantics; change both together.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "weaksight"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: str, what: str) -> str:
    """A single key chunk (camera id, service name...): no '/', no wildcards, no spaces."""
    if value == "*" or (isinstance(value, str) and _CHUNK.match(value)):
        return value
    raise ValueError(f"{what}: {value!r} is not a valid key chunk (letters, digits, '_', '-', '.')")


@dataclass(frozen=True)
class Keys:
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        for part in self.prefix.split("/"):
            check_chunk(part, "prefix")

    # --- streams per camera -----------------------------------------------------------------
    def frame(self, camera: str = "*") -> str:
        return f"{self.prefix}/cam/{check_chunk(camera, 'camera')}/frame"

    def proposals(self, camera: str = "*") -> str:
        return f"{self.prefix}/cam/{check_chunk(camera, 'camera')}/proposals"

    def semantic(self, camera: str = "*") -> str:
        return f"{self.prefix}/cam/{check_chunk(camera, 'camera')}/semantic"

    # --- labeler ----------------------------------------------------------------------------
    def labels(self) -> str:
        """LabelEvent stream (published after the store committed them)."""
        return f"{self.prefix}/labeler/labels"

    def labeler_api(self, verb: str = "*") -> str:
        """Queryable: acknowledged requests to the labeler (label, ingest, fetch crops, ...)."""
        return f"{self.prefix}/labeler/api/{check_chunk(verb, 'verb')}"

    def train_jobs(self, job_id: str = "*") -> str:
        """TrainJob announcements (a job was queued / changed state)."""
        return f"{self.prefix}/labeler/jobs/{check_chunk(job_id, 'job_id')}"

    def proposal_acks(self, camera: str = "*") -> str:
        """ProposalAck stream: proposal sets of `camera` the labeler has stored (the segmenter's outbox)."""
        return f"{self.prefix}/labeler/acks/{check_chunk(camera, 'camera')}"

    def job_queue(self, verb: str = "*") -> str:
        """Queryable: claim / heartbeat / complete / fail a train job (reply: Ack with the job)."""
        return f"{self.prefix}/labeler/queue/{check_chunk(verb, 'verb')}"

    # --- models -----------------------------------------------------------------------------
    def model_announce(self) -> str:
        return f"{self.prefix}/models/announce"

    def model_fetch(self, version: str = "*") -> str:
        """Queryable on the registry host: weights of a version, in chunks."""
        return f"{self.prefix}/models/registry/{check_chunk(version, 'version')}"

    def model_registry_api(self, verb: str = "*") -> str:
        return f"{self.prefix}/models/api/{check_chunk(verb, 'verb')}"

    # --- recognizer / trainer -----------------------------------------------------------------
    def features(self, instance: str = "*") -> str:
        """Queryable: FeatureRequest -> FeatureReply on a recognizer."""
        return f"{self.prefix}/recognizer/{check_chunk(instance, 'instance')}/features"

    def recognizer_control(self, instance: str = "*") -> str:
        return f"{self.prefix}/recognizer/{check_chunk(instance, 'instance')}/control"

    def train_progress(self, job_id: str = "*") -> str:
        return f"{self.prefix}/trainer/progress/{check_chunk(job_id, 'job_id')}"

    # --- every service ------------------------------------------------------------------------
    def status(self, service: str = "*", instance: str = "*") -> str:
        return f"{self.prefix}/status/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance')}"

    def alive(self, service: str = "*", instance: str = "*") -> str:
        return f"{self.prefix}/alive/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance')}"

    def all(self) -> str:
        return f"{self.prefix}/**"
