"""Every bound the contract puts on a sender's numbers, in one place (common/messages.py applies them).

A message is checked against these before a service allocates anything from it: a frame's or a proposal
set's image size, a crop's side, an array's element count, a list's length. The limits are far above what a
real camera or the segmenter produces (a 4K sensor is 2160 x 3840; the segmenter's crops are 64-224 px),
so they only ever refuse nonsense. A message over a limit is rejected with the field, the value and the
limit, counted under that reason in the service status, and skipped.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

MAX_IMAGE_SIDE = 8192  # pixels per side of a frame or a proposal set's image (and of a mask)
MIN_CROP_SIDE = 4  # a proposal's crop is S x S with MIN_CROP_SIDE <= S <= MAX_CROP_SIDE
MAX_CROP_SIDE = 1024
MAX_PROPOSALS = 4096  # proposals in one ProposalSet
MAX_POINTS = 1_000_000  # rows of a proposal's point sample
MAX_FEATURE_BATCH = 4096  # crops in one FeatureRequest
MAX_IDS = 100_000  # proposal ids in one LabelEvent / FeatureRequest
MAX_CLASSES = 1000  # classes a model or a job names
MAX_TEXT = 4096  # characters of a free-text field (an error, a detail)
MAX_NAME = 512  # characters of an id or a name (camera, video, proposal id, version, user)
MAX_INT = 2**53  # integers stored by the labeler (SQLite INTEGER, JSON numbers) stay exact below this
MAX_COORD_M = 1000.0  # |camera-frame coordinate| in metres (centroids, points, poses)
MIN_DEPTH_SCALE = 1e-6  # metres per depth unit: a micrometre ...
MAX_DEPTH_SCALE = 1.0  # ... to a metre
MAX_STAMP = 1e11  # unix seconds (year ~5138): a stamp must be finite and below this
MAX_MODEL_BYTES = 16 * 1024**3  # an announced weights file
MAX_LEASE_S = 7 * 24 * 3600.0  # a job lease
MAX_TIMINGS = 64  # entries of a timings_ms map
MAX_SET_ID = 64  # characters of a proposal set's id (the segmenter's outbox gives 32 hex chars)
MAX_ACK_IDS = 4096  # set ids in one ProposalAck (the labeler splits a larger ingest batch)

# counters fed by what a sender says about itself (Zenoh attachments): believed only this far
MAX_SEQ_GAP = 100_000  # a jump in a publisher's sequence number larger than this is not counted as lost
MAX_PUBLISHERS = 1024  # publishers whose sequence numbers one subscription remembers
MAX_REJECT_REASONS = 64  # distinct rejection reasons kept per service (the rest are counted as 'other')

# the labeler's feature worker: a proposal whose features fail this often is recorded as failed
MAX_FEATURE_ATTEMPTS = 3


# bounded scalars of the contract (common/limits.py); every float is finite unless it says otherwise
Name = Annotated[str, Field(max_length=MAX_NAME)]
Text = Annotated[str, Field(max_length=MAX_TEXT)]
SetId = Annotated[str, Field(max_length=MAX_SET_ID)]
Count = Annotated[int, Field(ge=0, le=MAX_INT)]
Seq = Annotated[int, Field(ge=-1, le=MAX_INT)]  # -1: unknown (frame_index)
Stamp = Annotated[float, Field(ge=0, le=MAX_STAMP)]
Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]
Side = Annotated[int, Field(gt=0, le=MAX_IMAGE_SIDE)]
Pixel = Annotated[int, Field(ge=0, le=MAX_IMAGE_SIDE)]
DepthScale = Annotated[float, Field(ge=MIN_DEPTH_SCALE, le=MAX_DEPTH_SCALE)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Loose = Annotated[float, Field(allow_inf_nan=True)]  # reported figures (a loss, a metric) may be NaN
Pose = Annotated[
    list[Annotated[list[Coord], Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)
]
Timings = Annotated[dict[str, float], Field(max_length=MAX_TIMINGS)]


class Part(BaseModel):
    """Base of the models nested in messages: the same strictness (finite floats) as `Message`."""

    model_config = ConfigDict(arbitrary_types_allowed=True, extra="ignore", allow_inf_nan=False)


def check_array(
    a: Any, field: str, ndim: int, dtype: Any, shape: tuple[int | None, ...] | None = None
) -> None:
    """`a` is a numpy array of `ndim` dims and `dtype`, its shape matching `shape` where not None."""
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{field}: expected an array, got {type(a).__name__}")
    if a.ndim != ndim or a.dtype != np.dtype(dtype):
        raise ValueError(f"{field}: expected a {ndim}-d {np.dtype(dtype)} array, got {a.shape} {a.dtype}")
    for i, want in enumerate(shape or ()):
        if want is not None and a.shape[i] != want:
            raise ValueError(f"{field}: shape {a.shape}, expected {tuple(shape)} (None: any)")


def check_crops(rgb: Any, depth: Any, field: str, batch: bool) -> None:
    """rgb (.., S, S, 3) uint8 and depth (.., S, S) uint16 with MIN_CROP_SIDE <= S <= MAX_CROP_SIDE."""
    lead = 1 if batch else 0
    check_array(rgb, f"{field}rgb_crop{'s' * batch}", 3 + lead, np.uint8)
    s = rgb.shape[lead]
    if not MIN_CROP_SIDE <= s <= MAX_CROP_SIDE or rgb.shape[lead + 1 :] != (s, 3):
        raise ValueError(
            f"{field}rgb_crop{'s' * batch}: shape {rgb.shape}, expected square S x S x 3 crops with "
            f"{MIN_CROP_SIDE} <= S <= {MAX_CROP_SIDE}"
        )
    check_array(depth, f"{field}depth_crop{'s' * batch}", 2 + lead, np.uint16, rgb.shape[: lead + 2])


def finite(value: float, field: str, lo: float | None = None, hi: float | None = None) -> float:
    """`value` if it is a finite number within [lo, hi]; else a ValueError naming the field and value."""
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{field}: must be finite, got {value!r}")
    if lo is not None and v < lo:
        raise ValueError(f"{field}: {value!r} is below {lo}")
    if hi is not None and v > hi:
        raise ValueError(f"{field}: {value!r} is above {hi}")
    return v


def finite_all(values: Any, field: str, bound: float | None = None) -> None:
    """Every number of a (nested) sequence or numeric array is finite (and |x| <= bound when given)."""
    a = np.asarray(values)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{field}: expected numbers, got dtype {a.dtype}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{field}: contains NaN or infinite values")
    if bound is not None and a.size and float(np.abs(a).max()) > bound:
        raise ValueError(f"{field}: |value| {float(np.abs(a).max()):g} is above {bound:g}")


def reason_of(text: str) -> str:
    """The counter name of a rejection: the field path before the first ':' with list indices as '*'
    (``ProposalSet.proposals.3.centroid: ...`` -> ``ProposalSet.proposals.*.centroid``), at most 80 chars."""
    head = text.split(":", 1)[0].strip() or "message"
    parts = ["*" if p.isdigit() else p for p in head.split(".")]
    return ".".join(parts)[:80]


class ReasonCounter:
    """Rejections counted by reason, with a bounded number of distinct reasons (a sender picks the text)."""

    def __init__(self, limit: int = MAX_REJECT_REASONS):
        self.limit = limit
        self.counts: dict[str, int] = {}
        self.total = 0

    def add(self, reason: str, n: int = 1) -> None:
        self.total += n
        if reason not in self.counts and len(self.counts) >= self.limit:
            reason = "other"
        self.counts[reason] = self.counts.get(reason, 0) + n
