"""The labeler API (CLI, web tools, demo, segmenter -> labeler): ``keys.labeler_api(verb)``, one verb each.

Parameters travel in the selector (``key?a=1;b=x``, values URL-quoted, see `selector`), a body where the
verb takes one (``ingest``: `ProposalSet`, ``label``: `LabelEvent`). The reply is, on the wire, the schema-2
`Ack` these verbs have always answered, so older clients and the segmenter's outbox (which decodes the
``ingest`` reply itself) keep working: a new reply kind would be an incompatible change that PROTOCOL.md's
rule answers with a new major version. What ``Ack.data`` holds is typed here, one model per verb: the server
validates its answer against it before replying (`server`), the client reads the reply into it
(`LabelerApiClient`). The models allow extra fields, so a field added later passes through older readers
(the within-a-major-version rule). ``crops`` is its own typed protocol (crops.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

from pydantic import BaseModel, ConfigDict, Field

from common.bus import Bus, Request
from common.codec import CodecError
from common.messages import Ack, LabelEvent, Message, ProposalSet
from common.protocols.base import ProtocolError, Refused, log

Summary = dict[str, Any]  # a stored row as the labeler lists it (proposal, job, history entry, GP run)


class ApiData(BaseModel):
    """``Ack.data`` of one verb. Extra fields are kept (added later, or a report's per-run details)."""

    model_config = ConfigDict(extra="allow")

    def detail(self) -> str:
        """The reply's ``Ack.detail``: a short human line."""
        return ""


class IngestData(ApiData):
    new: list[str] = Field(default_factory=list, description="proposal ids stored now")
    duplicate: list[str] = Field(default_factory=list, description="ids already stored (first copy wins)")


class LabelData(ApiData):
    event_id: str
    n: int = Field(description="proposals the event labelled")

    def detail(self) -> str:
        return f"labelled {self.n}"


class UndoData(ApiData):
    event_id: str
    proposal_ids: list[str] = Field(default_factory=list, description="proposals whose label changed back")

    def detail(self) -> str:
        return f"undid {self.event_id}"


class ListData(ApiData):
    total: int = Field(description="matching proposals in the whole store")
    offset: int = 0
    items: list[Summary] = Field(default_factory=list, description="proposal summaries with label and gp")


class ShowData(ApiData):
    item: Summary
    history: list[Summary] = Field(default_factory=list, description="the proposal's label history")


class PropagateData(ApiData):
    """The propagation report (services/labeler/propagation.py `format_report` prints it)."""

    tau: float | None = None
    n_proposals: int
    n_assigned: int
    gp_model_id: str | None = None
    job_id: str | None = Field(None, description="the train job queued afterwards, if one was")

    def detail(self) -> str:
        return f"assigned {self.n_assigned} of {self.n_proposals}"


class EnqueueData(ApiData):
    job: Summary = Field(description="the queued TrainJob's summary (no samples; n_samples)")

    def detail(self) -> str:
        return f"queued {self.job.get('job_id')}"


class SuggestData(ApiData):
    items: list[Summary] = Field(default_factory=list, description="{proposal_id, id, score, method, ...}")


class ReportData(ApiData):
    n_proposals: int
    features_missing: int = Field(0, description="stored proposals without features of the current model")
    features_failed: int = 0
    feature_model: str | None = None
    labels: Summary = Field(default_factory=dict, description="label counts")
    last_propagation: Summary | None = None
    jobs: list[Summary] = Field(default_factory=list, description="the latest jobs")


class JobsData(ApiData):
    jobs: list[Summary] = Field(default_factory=list)


class CaptureData(ApiData):
    video: str
    label: str | None = None
    captures: int = Field(0, description="videos with a declared capture")


@dataclass(frozen=True)
class Verb:
    body: type[Message] | None  # the request body, None: parameters only
    data: type[ApiData]  # the reply's Ack.data


VERBS: dict[str, Verb] = {
    "ingest": Verb(ProposalSet, IngestData),
    "label": Verb(LabelEvent, LabelData),
    "undo": Verb(None, UndoData),
    "list": Verb(None, ListData),
    "show": Verb(None, ShowData),
    "propagate": Verb(None, PropagateData),
    "enqueue": Verb(None, EnqueueData),
    "suggest": Verb(None, SuggestData),
    "report": Verb(None, ReportData),
    "jobs": Verb(None, JobsData),
    "capture": Verb(None, CaptureData),
}


def selector(key: str, **kw: Any) -> str:
    """``key?k=v;...`` with URL-quoted values; None values are left out (the node's parameter convention)."""
    parts = [f"{k}={quote(str(v), safe='')}" for k, v in kw.items() if v is not None]
    return key + ("?" + ";".join(parts) if parts else "")


class LabelerApiClient:
    """The client of every Ack verb. Raises `Refused` when the labeler says no (its detail names the field
    and value), `ProtocolError` when there is no usable reply."""

    def __init__(self, bus: Bus, timeout: float | None = None):
        self.bus, self.timeout = bus, timeout

    def call(
        self, verb: str, body: Message | None = None, timeout: float | None = None, **params: Any
    ) -> ApiData:
        spec = VERBS[verb]
        key = selector(self.bus.keys.labeler_api(verb), **params)
        try:
            ack = self.bus.request_one(key, body, Ack, timeout or self.timeout)
        except CodecError as e:
            raise ProtocolError(f"{key}: the reply does not decode: {e}") from None
        if not ack.ok:
            raise Refused(ack.detail, ack)
        try:
            return spec.data.model_validate(ack.data)
        except ValueError as e:  # pydantic's ValidationError is one
            raise ProtocolError(f"{key}: the reply's data is not a {spec.data.__name__}: {e}") from None

    def ingest(self, pset: ProposalSet) -> IngestData:
        return self.call("ingest", pset)  # type: ignore[return-value]

    def label(self, ev: LabelEvent) -> LabelData:
        return self.call("label", ev)  # type: ignore[return-value]

    def undo(self, event_id: str | None, source: str | None, user: str | None) -> UndoData:
        return self.call("undo", event_id=event_id, source=source, user=user)  # type: ignore[return-value]

    def list(self, **params: Any) -> ListData:
        return self.call("list", **params)  # type: ignore[return-value]

    def show(self, proposal_id: str) -> ShowData:
        return self.call("show", id=proposal_id)  # type: ignore[return-value]

    def propagate(self, tau: float | None, enqueue: bool | None, controlled: bool | None) -> PropagateData:
        flags = {
            k: None if v is None else int(v) for k, v in (("enqueue", enqueue), ("controlled", controlled))
        }
        return self.call("propagate", tau=tau, **flags)  # type: ignore[return-value]

    def enqueue(self, eta: float | None, preset: str | None, arch: str | None) -> EnqueueData:
        return self.call("enqueue", eta=eta, preset=preset, arch=arch)  # type: ignore[return-value]

    def suggest(self, n: int, video: str | None) -> SuggestData:
        return self.call("suggest", n=n, video=video)  # type: ignore[return-value]

    def report(self, timeout: float | None = None) -> ReportData:
        return self.call("report", timeout=timeout)  # type: ignore[return-value]

    def jobs(self, state: str | None) -> JobsData:
        return self.call("jobs", state=state)  # type: ignore[return-value]

    def capture(self, video: str, label: str | None) -> CaptureData:
        return self.call("capture", video=video, label=label or "")  # type: ignore[return-value]


class _WrongBody(ValueError):
    pass


def server(
    verb: str,
    fn: Callable[[Request], ApiData | dict[str, Any]],
    errors: tuple[type[BaseException], ...] = (ValueError,),
    on_refused: Callable[[str], None] | None = None,
) -> Callable[[Request], Ack]:
    """The Bus.serve handler of one verb: ``fn`` answers with the verb's data (a dict is validated into
    it); one of ``errors`` becomes ``Ack(ok=False, detail=...)`` instead of a transport error, and so does a
    body of the wrong type. Anything else is a server bug: a transport error (the bus logs it, serves on)."""
    spec = VERBS[verb]

    def handle(req: Request) -> Ack:
        try:
            if spec.body is not None and not isinstance(req.msg, spec.body):
                raise _WrongBody(f"{verb}: the request body must be a {spec.body.kind}")
            out = fn(req)
        except (_WrongBody, *errors) as e:
            detail = str(e)
            log.info("%s: refused: %s", req.key, detail)
            if on_refused is not None:
                on_refused(detail)
            return Ack(ok=False, detail=detail)
        data = out if isinstance(out, spec.data) else spec.data.model_validate(out)
        # exclude_unset: the wire carries what the handler said, as before the models existed
        return Ack(ok=True, detail=data.detail(), data=data.model_dump(exclude_unset=True))

    return handle


__all__ = [
    "VERBS",
    "ApiData",
    "CaptureData",
    "EnqueueData",
    "IngestData",
    "JobsData",
    "LabelData",
    "LabelerApiClient",
    "ListData",
    "PropagateData",
    "ReportData",
    "ShowData",
    "SuggestData",
    "UndoData",
    "Verb",
    "selector",
    "server",
]
