"""The message contract: every model that crosses the bus, with one schema version.

Versioning rule (see docs/PROTOCOL.md): `SCHEMA_VERSION` is a major version. Within a major version fields
are only ever *added*, always with a default, and readers ignore fields they do not know, so old readers
keep working with new writers and vice versa. Removing, renaming or changing the meaning/type of a field
bumps the major version; a reader refuses a message of another major version with a clear error.

Arrays are numpy arrays on the Python side; on the wire the codec writes them as
``{"$nd": codec, "dtype", "shape", "data"}`` maps (see common/codec.py).
"""

from __future__ import annotations

import time
import uuid
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainValidator, WithJsonSchema, field_validator

SCHEMA_VERSION = 2  # 2: large raw arrays travel out of line (common/codec.py)

_ND_JSON_SCHEMA = {
    "type": "object",
    "description": "numpy array: {'$nd': 'raw'|'png'|'jpeg', 'dtype': numpy dtype str, 'shape': [int], 'data': bytes}",
    "properties": {
        "$nd": {"enum": ["raw", "png", "jpeg"]},
        "dtype": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer"}},
        "data": {"type": "string", "contentEncoding": "binary"},
    },
    "required": ["$nd", "dtype", "shape", "data"],
}


def _as_array(v: Any) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    if isinstance(v, list | tuple):
        return np.asarray(v)
    raise ValueError(f"expected a numpy array, got {type(v).__name__}")


NDArray = Annotated[np.ndarray, PlainValidator(_as_array), WithJsonSchema(_ND_JSON_SCHEMA)]


class Message(BaseModel):
    """Base of every bus message. Unknown fields are ignored so that additive changes never break readers."""

    model_config = ConfigDict(arbitrary_types_allowed=True, extra="ignore", validate_assignment=False)
    kind: ClassVar[str] = "Message"
    schema_version: int = SCHEMA_VERSION

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        cls.kind = cls.__name__


def now() -> float:
    return time.time()


def new_id() -> str:
    return uuid.uuid4().hex


class CameraIntrinsics(BaseModel):
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float

    @field_validator("cx", "cy")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not np.isfinite(v):
            raise ValueError(f"principal point must be finite, got {v}")
        return v

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


class Frame(Message):
    """One RGB-D frame from a camera (bridge -> segmenter)."""

    camera_id: str
    seq: int = Field(ge=0)
    stamp: float = Field(default_factory=now, description="capture time, unix seconds")
    intrinsics: CameraIntrinsics
    depth_scale: float = Field(0.001, gt=0, description="metres per depth unit")
    pose: list[list[float]] | None = Field(None, description="4x4 camera-to-world, row major")
    color: NDArray = Field(description="(H, W, 3) uint8 RGB")
    depth: NDArray = Field(description="(H, W) uint16 depth in depth_scale units, 0 = no reading")
    video: str = Field("", description="video / session id for provenance")
    frame_index: int = -1
    source: str = ""


class RLEMask(BaseModel):
    """COCO-style uncompressed RLE over the full image, column-major (as pycocotools)."""

    model_config = ConfigDict(arbitrary_types_allowed=True)
    size: tuple[int, int] = Field(description="(height, width)")
    counts: NDArray = Field(description="uint32 run lengths, starting with a run of zeros")


class Proposal(Message):
    """One objectness proposal: a 3D cluster back-projected to the image."""

    proposal_id: str = Field(description="globally unique: '<camera>/<video>/<seq>/<index>'")
    index: int = Field(ge=0)
    box: tuple[int, int, int, int] = Field(description="x0, y0, x1, y1 (exclusive) in image pixels")
    mask: RLEMask
    centroid: tuple[float, float, float] = Field(description="camera frame, metres")
    extent: tuple[float, float, float] = Field(description="axis-aligned size, metres")
    num_points: int = Field(ge=0)
    rgb_crop: NDArray = Field(description="(S, S, 3) uint8, object centred, mask applied")
    depth_crop: NDArray = Field(description="(S, S) uint16 in the set's depth_scale units, mask applied")
    points: NDArray | None = Field(None, description="(N, 3) float32 camera-frame sample of the cluster")
    score: float = 1.0


class ProposalSet(Message):
    """Every proposal of one frame (segmenter -> recognizer, labeler)."""

    camera_id: str
    seq: int
    stamp: float = Field(default_factory=now)
    frame_stamp: float = 0.0
    video: str = ""
    frame_index: int = -1
    image_size: tuple[int, int] = Field(description="(height, width)")
    intrinsics: CameraIntrinsics | None = None
    pose: list[list[float]] | None = None
    depth_scale: float = 0.001
    method: str = "conditional"
    proposals: list[Proposal] = Field(default_factory=list)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    status: Literal["ok", "empty", "timeout", "error"] = "ok"
    error: str = ""
    set_id: str = Field(
        "", max_length=64, description="unique per set (the segmenter's outbox); the labeler acks it"
    )


class ProposalResult(BaseModel):
    proposal_id: str
    index: int
    usable: bool = True
    reason: str = Field("", description="why an unusable proposal was not classified")
    class_index: int = Field(-1, description="index into SemanticResult.classes; -1 when unusable")
    class_name: str = ""
    probability: float = 0.0
    probabilities: list[float] = Field(default_factory=list)
    box: tuple[int, int, int, int] | None = None


class SemanticResult(Message):
    """Recognition of one frame (recognizer -> anyone)."""

    camera_id: str
    seq: int
    stamp: float = Field(default_factory=now)
    frame_stamp: float = 0.0
    video: str = ""
    frame_index: int = -1
    model_version: str
    model_is_default: bool = Field(description="true while no trained model has been deployed")
    classes: list[str]
    results: list[ProposalResult] = Field(default_factory=list)
    label_map: NDArray | None = Field(None, description="(H, W) uint8: 0 background, k = classes[k-1]")
    confidence_map: NDArray | None = Field(None, description="(H, W) uint8: probability x 255")
    cloud: NDArray | None = Field(
        None, description="(N, 5) float32: x, y, z (world if pose else camera), class k, p"
    )
    timings_ms: dict[str, float] = Field(default_factory=dict)


class LabelEvent(Message):
    """A label given to (or taken from) proposals; manual from a person, 'gp' from propagation."""

    event_id: str = Field(default_factory=new_id)
    proposal_ids: list[str]
    label: str | None = Field(description="category name; None removes the label")
    source: Literal["manual", "gp", "import"] = "manual"
    confidence: float | None = None
    gp_model_id: str | None = None
    user: str = ""
    stamp: float = Field(default_factory=now)


class TrainSample(BaseModel):
    proposal_id: str
    label: str
    source: Literal["manual", "gp", "import"]
    confidence: float | None = None


class TrainJob(Message):
    """An immutable snapshot of the labelled set to train on (labeler -> trainer)."""

    job_id: str = Field(default_factory=new_id)
    created: float = Field(default_factory=now)
    snapshot_id: str = ""
    classes: list[str]
    samples: list[TrainSample] = Field(default_factory=list)
    eta: float = Field(1.0, ge=0.0, le=1.0, description="loss weight of GP-labelled samples")
    preset: str = "cpu"
    arch: Literal["paper", "lite"] = "lite"
    base_model: str | None = None
    state: Literal["queued", "claimed", "done", "failed"] = "queued"
    claimed_by: str | None = None
    lease_until: float | None = None
    result_model: str | None = None
    error: str = ""


class TrainProgress(Message):
    job_id: str
    trainer: str
    stage: str
    step: int
    total: int
    loss: float | None = None
    message: str = ""
    stamp: float = Field(default_factory=now)


class ModelAnnouncement(Message):
    """A registered model version (trainer -> recognizer, labeler). Weights are fetched by `fetch_key`."""

    version: str
    action: Literal["deploy", "rollback", "registered"] = "deploy"
    arch: Literal["paper", "lite"]
    classes: list[str]
    created: float = Field(default_factory=now)
    parent: str | None = None
    job_id: str | None = None
    sha256: str = ""
    size_bytes: int = 0
    fetch_key: str = ""
    metrics: dict[str, float] = Field(default_factory=dict)
    rgb_init: str = Field("", description="how the RGB-Net was initialised: imagenet | synthetic | random")


class ServiceStatus(Message):
    service: str
    instance: str
    host: str = ""
    pid: int = 0
    started: float = 0.0
    uptime_s: float = 0.0
    state: Literal["starting", "running", "stopping", "stopped", "error"] = "running"
    messages_in: int = 0
    messages_out: int = 0
    errors: int = 0
    dropped: int = 0
    skipped: int = 0
    last_error: str = ""
    counters: dict[str, float] = Field(default_factory=dict)
    config: dict[str, Any] = Field(default_factory=dict)


class FeatureRequest(Message):
    """Batch feature request to a recognizer (labeler -> recognizer): crops in, [fc7_RGB, fc7_D] out."""

    request_id: str = Field(default_factory=new_id)
    proposal_ids: list[str] = Field(default_factory=list)
    rgb_crops: NDArray = Field(description="(B, S, S, 3) uint8")
    depth_crops: NDArray = Field(description="(B, S, S) uint16")
    depth_scale: float = 0.001


class FeatureReply(Message):
    request_id: str
    model_version: str
    features: NDArray = Field(description="(B, d_rgb + d_depth) float16")
    block_dims: tuple[int, int]
    error: str = ""


class ProposalAck(Message):
    """The labeler stored these proposal sets (labeler -> segmenter outboxes, ``proposal_acks(camera)``):
    published after the commit, for new and already stored sets alike; unknown ids are ignored."""

    set_ids: list[str] = Field(default_factory=list, max_length=4096)
    labeler: str = Field("", description="instance that stored them")
    stamp: float = Field(default_factory=now)


class Ack(Message):
    """Reply to a request that must be acknowledged (ingest, label, claim)."""

    ok: bool
    detail: str = ""
    data: dict[str, Any] = Field(default_factory=dict)


# --- typed request/reply protocols (common/protocols/: one client and one server helper each) -------------

CROP_PAGE = 64  # crops per CropPage by default (~1.4 MB of 64x64 crops)
CROP_PAGE_MAX = 512  # the most crops one page may carry


class Reply(Message):
    """Base of the protocol replies: ``ok=False`` comes with a ``detail`` naming the bad field and value."""

    ok: bool = True
    detail: str = ""


class JobClaim(Message):
    """Claim the oldest queued job, or one whose lease ran out (trainer -> labeler, ``job_queue('claim')``)."""

    trainer: str = Field(min_length=1, description="the claiming trainer's instance name")
    lease_s: float | None = Field(None, gt=0, description="lease length; None: the queue's default")


class JobHeartbeat(Message):
    """Renew the lease of a claimed job (``job_queue('heartbeat')``); refused when the lease was lost."""

    job_id: str = Field(min_length=1)
    trainer: str = Field(min_length=1)
    lease_s: float | None = Field(None, gt=0)


class JobComplete(Message):
    """A claimed job ended with a registered model (``job_queue('complete')``)."""

    job_id: str = Field(min_length=1)
    trainer: str = Field(min_length=1)
    model: str = Field(min_length=1, description="the registry version the job produced")


class JobFail(Message):
    """A claimed job failed (``job_queue('fail')``): ended, or queued again with ``requeue``."""

    job_id: str = Field(min_length=1)
    trainer: str = Field(min_length=1)
    error: str = ""
    requeue: bool = False


class JobReply(Reply):
    """Reply of every job-queue verb: the job after the change (None: nothing to claim)."""

    job: TrainJob | None = Field(
        None, description="with its samples on claim; heartbeat, complete and fail leave samples empty"
    )


class CropPageRequest(Message):
    """One page of stored crops (trainer, demo -> labeler, ``labeler_api('crops')``): a job's or given ids'."""

    job_id: str = Field("", description="the job whose samples to page through, or ''")
    proposal_ids: list[str] = Field(default_factory=list, description="else these proposals, in this order")
    offset: int = Field(0, ge=0)
    limit: int = Field(CROP_PAGE, ge=1, le=CROP_PAGE_MAX)

    @field_validator("proposal_ids", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        return [i for i in v.split(",") if i] if isinstance(v, str) else v  # 'a,b' from a selector


class CropItem(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)
    proposal_id: str
    label: str | None = None
    source: str | None = Field(None, description="manual | gp | import (the job's, or the current label's)")
    confidence: float | None = None
    depth_scale: float = 0.001
    box: tuple[int, int, int, int] | None = None
    rgb: NDArray = Field(description="(S, S, 3) uint8, mask applied")
    depth: NDArray = Field(description="(S, S) uint16 in depth_scale units, mask applied")


class CropPage(Reply):
    job_id: str = ""
    total: int = Field(0, description="samples (or ids) in the whole request")
    offset: int = 0
    next_offset: int | None = Field(None, description="offset of the next page; None after the last")
    items: list[CropItem] = Field(default_factory=list)


class ModelInfo(BaseModel):
    """A registered model version as the registry records it (services/trainer/registry.py ModelRecord)."""

    version: str
    arch: str
    classes: list[str]
    created: float = 0.0
    job_id: str | None = None
    snapshot_id: str = ""
    parent: str | None = None
    metrics: dict[str, float] = Field(default_factory=dict)
    rgb_init: str = ""
    sha256: str = ""
    size_bytes: int = 0
    file: str = ""
    extra: dict[str, Any] = Field(default_factory=dict)


class RegistryList(Message):
    """List the registered models (operators, tools -> trainer, ``model_registry_api('list')``)."""


class RegistryListing(Reply):
    models: list[ModelInfo] = Field(default_factory=list, description="oldest first")
    deployed: str | None = None


class RegistryVersion(Message):
    """show | promote | rollback one version (``model_registry_api(verb)``); '' = latest (show, promote) or
    the one deployed before (rollback)."""

    version: str = ""


class RegistryRecord(Reply):
    record: ModelInfo | None = None


class WeightsChunkRequest(Message):
    """Chunk ``index`` of a model's weights file (recognizer, CLI -> trainer, ``model_fetch(version)``; the
    key's version may be an alias: ``deployed``, ``latest``)."""

    index: int = Field(0, ge=0)


class WeightsChunk(Reply):
    version: str = Field("", description="the resolved version: fetch the other chunks from its key")
    index: int = 0
    num_chunks: int = 0
    chunk_bytes: int = 0
    size_bytes: int = 0
    sha256: str = Field("", description="of the whole file")
    data: bytes = b""
    record: ModelInfo | None = Field(None, description="sent with chunk 0")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        Frame,
        Proposal,
        ProposalSet,
        SemanticResult,
        LabelEvent,
        TrainJob,
        TrainProgress,
        ModelAnnouncement,
        ServiceStatus,
        FeatureRequest,
        FeatureReply,
        ProposalAck,
        Ack,
        JobClaim,
        JobHeartbeat,
        JobComplete,
        JobFail,
        JobReply,
        CropPageRequest,
        CropPage,
        RegistryList,
        RegistryListing,
        RegistryVersion,
        RegistryRecord,
        WeightsChunkRequest,
        WeightsChunk,
    )
}
