"""The message contract: every model that crosses the bus, with one schema version.

Versioning rule (see docs/PROTOCOL.md): `SCHEMA_VERSION` is a major version. Within a major version fields
are only ever *added*, always with a default, and readers ignore fields they do not know, so old readers
keep working with new writers and vice versa. Removing, renaming or changing the meaning/type of a field
bumps the major version; a reader refuses a message of another major version with a clear error.

Arrays are numpy arrays on the Python side; on the wire the codec writes them as
``{"$nd": codec, "dtype", "shape", "data"}`` maps (see common/codec.py).

Bounds (common/limits.py): every number a sender gives is checked here, at decode, before a service
allocates from it: image and crop sizes, finite coordinates and scores, list lengths, array shapes and
dtypes consistent with the fields that describe them. A message outside them is refused, counted by reason.

Longer than 500 lines because the whole contract is one file a reader can check in one place: every type
that crosses the bus with its bounds beside each field (the limits and the checking helpers are in
common/limits.py).
"""

from __future__ import annotations

import time
import uuid
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainValidator,
    WithJsonSchema,
    field_validator,
    model_validator,
)

from common import limits as L
from common.limits import (
    Coord,
    DepthScale,
    Loose,
    Name,
    Part,
    Pixel,
    Pose,
    Probability,
    Seq,
    SetId,
    Side,
    Stamp,
    Text,
    Timings,
    check_array,
    check_crops,
    finite_all,
)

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

    model_config = ConfigDict(
        arbitrary_types_allowed=True, extra="ignore", validate_assignment=False, allow_inf_nan=False
    )
    kind: ClassVar[str] = "Message"
    schema_version: int = SCHEMA_VERSION

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        cls.kind = cls.__name__


def now() -> float:
    return time.time()


def new_id() -> str:
    return uuid.uuid4().hex


class CameraIntrinsics(Part):
    width: Side
    height: Side
    fx: float = Field(gt=0, le=1e7)
    fy: float = Field(gt=0, le=1e7)
    cx: float = Field(ge=-1e7, le=1e7)
    cy: float = Field(ge=-1e7, le=1e7)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


class Frame(Message):
    """One RGB-D frame from a camera (bridge -> segmenter)."""

    camera_id: Name
    seq: int = Field(ge=0, le=L.MAX_INT)
    stamp: Stamp = Field(default_factory=now, description="capture time, unix seconds")
    intrinsics: CameraIntrinsics
    depth_scale: DepthScale = Field(0.001, description="metres per depth unit")
    pose: Pose | None = Field(None, description="4x4 camera-to-world, row major")
    color: NDArray = Field(description="(H, W, 3) uint8 RGB")
    depth: NDArray = Field(description="(H, W) uint16 depth in depth_scale units, 0 = no reading")
    video: Name = Field("", description="video / session id for provenance")
    frame_index: Seq = -1
    source: Text = ""

    @model_validator(mode="after")
    def _images(self) -> Frame:
        k = self.intrinsics
        check_array(self.color, "color", 3, np.uint8, (k.height, k.width, 3))
        check_array(self.depth, "depth", 2, np.uint16, (k.height, k.width))
        return self


class RLEMask(Part):
    """COCO-style uncompressed RLE over the full image, column-major (as pycocotools)."""

    size: tuple[Side, Side] = Field(description="(height, width)")
    counts: NDArray = Field(description="uint32 run lengths, starting with a run of zeros")

    @model_validator(mode="after")
    def _runs(self) -> RLEMask:
        c, (h, w) = self.counts, self.size
        if not isinstance(c, np.ndarray) or c.ndim != 1 or c.dtype.kind not in "iu":
            raise ValueError(f"mask.counts: expected a 1-d integer array, got {getattr(c, 'shape', c)!r}")
        if c.size > h * w + 1:
            raise ValueError(f"mask.counts: {c.size} runs for a {h}x{w} mask")
        if c.size and (int(c.min()) < 0 or int(c.astype(np.int64).sum()) != h * w):
            raise ValueError(f"mask.counts: runs must be >= 0 and sum to {h * w} ({h}x{w})")
        return self


class Proposal(Message):
    """One objectness proposal: a 3D cluster back-projected to the image."""

    proposal_id: Name = Field(description="globally unique: '<camera>/<video>/<seq>/<index>'")
    index: int = Field(ge=0, le=L.MAX_INT)
    box: tuple[Pixel, Pixel, Pixel, Pixel] = Field(description="x0, y0, x1, y1 (exclusive) in image pixels")
    mask: RLEMask
    centroid: tuple[Coord, Coord, Coord] = Field(description="camera frame, metres")
    extent: tuple[float, float, float] = Field(description="axis-aligned size, metres")
    num_points: int = Field(ge=0, le=L.MAX_IMAGE_SIDE**2)
    rgb_crop: NDArray = Field(description="(S, S, 3) uint8, object centred, mask applied")
    depth_crop: NDArray = Field(description="(S, S) uint16 in the set's depth_scale units, mask applied")
    points: NDArray | None = Field(None, description="(N, 3) float32 camera-frame sample of the cluster")
    score: float = Field(1.0, ge=-1e6, le=1e6)

    @model_validator(mode="after")
    def _arrays(self) -> Proposal:
        if not all(0 <= e <= 2 * L.MAX_COORD_M for e in self.extent):
            raise ValueError(f"extent: {self.extent} must lie in [0, {2 * L.MAX_COORD_M}] m")
        check_crops(self.rgb_crop, self.depth_crop, "", batch=False)
        if self.points is not None:
            check_array(self.points, "points", 2, self.points.dtype, (None, 3))
            if len(self.points) > L.MAX_POINTS:
                raise ValueError(f"points: {len(self.points)} rows, over the limit of {L.MAX_POINTS}")
            finite_all(self.points, "points", L.MAX_COORD_M)
        return self


class ProposalSet(Message):
    """Every proposal of one frame (segmenter -> recognizer, labeler)."""

    camera_id: Name
    seq: int = Field(ge=0, le=L.MAX_INT)
    stamp: Stamp = Field(default_factory=now)
    frame_stamp: Stamp = 0.0
    video: Name = ""
    frame_index: Seq = -1
    image_size: tuple[Pixel, Pixel] = Field(description="(height, width); (0, 0) in an error set")
    intrinsics: CameraIntrinsics | None = None
    pose: Pose | None = None
    depth_scale: DepthScale = 0.001
    method: Name = "conditional"
    proposals: list[Proposal] = Field(default_factory=list, max_length=L.MAX_PROPOSALS)
    timings_ms: Timings = Field(default_factory=dict)
    status: Literal["ok", "empty", "timeout", "error"] = "ok"
    error: Text = ""
    set_id: SetId = Field("", description="unique per set (the segmenter's outbox); the labeler acks it")

    @model_validator(mode="after")
    def _consistent(self) -> ProposalSet:
        h, w = self.image_size
        k = self.intrinsics
        if k is not None and (k.height, k.width) != (h, w):
            raise ValueError(f"image_size: {self.image_size} != the intrinsics' {(k.height, k.width)}")
        for i, p in enumerate(self.proposals):
            if tuple(p.mask.size) != (h, w):
                raise ValueError(f"proposals.{i}.mask.size: {tuple(p.mask.size)} != image_size {(h, w)}")
            x0, y0, x1, y1 = p.box
            if x1 > w or y1 > h or x0 > x1 or y0 > y1:
                raise ValueError(f"proposals.{i}.box: {tuple(p.box)} is not inside a {h}x{w} image")
        return self


class ProposalResult(BaseModel):
    proposal_id: str
    index: int
    usable: bool = True
    reason: str = Field("", description="why an unusable proposal was not classified")
    class_index: int = Field(-1, description="index into SemanticResult.classes; -1 when unusable")
    class_name: str = ""
    probability: float = 0.0
    probabilities: list[float] = Field(
        default_factory=list, description="per class; track-fused (mean over the object's views) when tracked"
    )
    box: tuple[int, int, int, int] | None = None
    track_id: int = Field(-1, description="the object's track in this camera's stream; -1 when not tracked")
    views: int = Field(1, description="views of the track fused into probabilities, this frame's included")
    frame_probabilities: list[float] = Field(
        default_factory=list, description="this frame's own per-class probabilities when tracked, else []"
    )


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

    event_id: Name = Field(default_factory=new_id)
    proposal_ids: list[Name] = Field(max_length=L.MAX_IDS)
    label: Name | None = Field(description="category name; None removes the label")
    source: Literal["manual", "gp", "import"] = "manual"
    confidence: Probability | None = None
    gp_model_id: Name | None = None
    user: Name = ""
    stamp: Stamp = Field(default_factory=now)


class TrainSample(Part):
    proposal_id: Name
    label: Name
    source: Literal["manual", "gp", "import"]
    confidence: Probability | None = None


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
    loss: Loose | None = None
    message: str = ""
    stamp: float = Field(default_factory=now)


class ModelAnnouncement(Message):
    """A registered model version (trainer -> recognizer, labeler). Weights are fetched by `fetch_key`."""

    version: Name
    action: Literal["deploy", "rollback", "registered"] = "deploy"
    arch: Literal["paper", "lite"]
    classes: list[Name] = Field(max_length=L.MAX_CLASSES)
    created: Stamp = Field(default_factory=now)
    parent: Name | None = None
    job_id: Name | None = None
    sha256: str = Field("", pattern="^([0-9a-fA-F]{64})?$")
    size_bytes: int = Field(0, ge=0, le=L.MAX_MODEL_BYTES)
    fetch_key: Name = ""
    metrics: dict[str, Loose] = Field(default_factory=dict, max_length=L.MAX_TIMINGS)
    rgb_init: Name = Field("", description="how the RGB-Net was initialised: imagenet | synthetic | random")
    signature: Name = Field("", description="ed25519 signature of the model statement (common/signing.py)")
    signer: Name = Field("", description="the signing public key, 'ed25519 <base64>'")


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
    counters: dict[str, Loose] = Field(default_factory=dict)
    config: dict[str, Any] = Field(default_factory=dict)
    rejected: int = Field(0, description="input messages refused (malformed or out of bounds)")
    rejected_reasons: dict[str, int] = Field(default_factory=dict, description="reason (field) -> count")


class FeatureRequest(Message):
    """Batch feature request to a recognizer (labeler -> recognizer): crops in, [fc7_RGB, fc7_D] out."""

    request_id: str = Field(default_factory=new_id)
    proposal_ids: list[Name] = Field(default_factory=list, max_length=L.MAX_IDS)
    rgb_crops: NDArray = Field(description="(B, S, S, 3) uint8")
    depth_crops: NDArray = Field(description="(B, S, S) uint16")
    depth_scale: DepthScale = 0.001

    @model_validator(mode="after")
    def _batch(self) -> FeatureRequest:
        check_crops(self.rgb_crops, self.depth_crops, "", batch=True)
        b = len(self.rgb_crops)
        if b > L.MAX_FEATURE_BATCH:
            raise ValueError(f"rgb_crops: {b} crops, over the limit of {L.MAX_FEATURE_BATCH} per request")
        if self.proposal_ids and len(self.proposal_ids) != b:
            raise ValueError(f"proposal_ids: {len(self.proposal_ids)} ids for {b} crops")
        return self


class FeatureReply(Message):
    request_id: Name
    model_version: Name
    features: NDArray = Field(description="(B, d_rgb + d_depth) float16")
    block_dims: tuple[int, int] = Field(description="(d_rgb, d_depth)")
    error: Text = ""

    @model_validator(mode="after")
    def _dims(self) -> FeatureReply:
        f = self.features
        check_array(f, "features", 2, f.dtype if isinstance(f, np.ndarray) else np.float16)
        if f.size and (f.shape[1] != sum(self.block_dims) or min(self.block_dims) < 0):
            raise ValueError(f"features: {f.shape[1]} columns, block_dims {self.block_dims} say otherwise")
        finite_all(f, "features")
        return self


class ProposalAck(Message):
    """The labeler stored these proposal sets (labeler -> segmenter outboxes, ``proposal_acks(camera)``):
    published after the commit, for new and already stored sets alike; unknown ids are ignored."""

    set_ids: list[SetId] = Field(default_factory=list, max_length=L.MAX_ACK_IDS)
    labeler: Name = Field("", description="instance that stored them")
    stamp: Stamp = Field(default_factory=now)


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

    trainer: str = Field(
        min_length=1, max_length=L.MAX_NAME, description="the claiming trainer's instance name"
    )
    lease_s: float | None = Field(
        None, gt=0, le=L.MAX_LEASE_S, description="lease length; None: the queue's default"
    )


class JobHeartbeat(Message):
    """Renew the lease of a claimed job (``job_queue('heartbeat')``); refused when the lease was lost."""

    job_id: str = Field(min_length=1, max_length=L.MAX_NAME)
    trainer: str = Field(min_length=1, max_length=L.MAX_NAME)
    lease_s: float | None = Field(None, gt=0, le=L.MAX_LEASE_S)
    lease: Name = Field("", description="the lease token the claim's reply gave (only its holder may renew)")


class JobComplete(Message):
    """A claimed job ended with a registered model (``job_queue('complete')``)."""

    job_id: str = Field(min_length=1)
    trainer: str = Field(min_length=1)
    model: str = Field(min_length=1, description="the registry version the job produced")
    lease: Name = Field("", description="the lease token of the claim")
    record: ModelInfo | None = Field(None, description="the produced model's registry record, signed")


class JobFail(Message):
    """A claimed job failed (``job_queue('fail')``): ended, or queued again with ``requeue``."""

    job_id: str = Field(min_length=1)
    trainer: str = Field(min_length=1)
    error: str = ""
    requeue: bool = False
    lease: Name = Field("", description="the lease token of the claim")


class JobReply(Reply):
    """Reply of every job-queue verb: the job after the change (None: nothing to claim)."""

    job: TrainJob | None = Field(
        None, description="with its samples on claim; heartbeat, complete and fail leave samples empty"
    )
    lease: str = Field(
        "", description="on claim only: the secret lease token heartbeat/complete/fail must give"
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
    signature: str = Field("", description="ed25519 signature of the model statement (common/signing.py)")
    signer: str = Field("", description="the signing public key, 'ed25519 <base64>'")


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
