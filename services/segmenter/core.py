"""Segmenter core: a Frame in, a ProposalSet of boundary-aware 3D objectness proposals out (no Zenoh here).

Methods (``SegmenterConfig.method``):

- ``"paper"``: the paper's rule applied literally on ~1 cm cells: C = C_d AND (C_s OR C_c) with
  sigma_d = 2 cm, sigma_s = 10 degrees between normals, sigma_c = 8 intensity levels.
- ``"refined"`` (default): the same cells and thresholds, plus what scores better on ground truth: normals
  over a wider baseline and smoothed, convex creases connect up to a larger angle (box top to side, the
  curve of a can), colour alone connects only nearly aligned surfaces, fragments below the size limit
  merge into their neighbour instead of being dropped, and objects lower than the plane inlier distance
  (a chain, a cloth lying on the table) come back from the planes (services/segmenter/relief.py; off with
  ``SegmenterConfig.without_relief()``).
- ``"dbscan"``: the comparison baseline, Open3D plane removal + ``cluster_dbscan`` on a voxel grid
  (services/segmenter/baseline.py), with the same proposal outputs.

``Segmenter.process`` never raises for a bad frame: it returns status "error" (bad input, named field and
value), "empty" (nothing found) or "timeout" (the per-frame budget ran out; the count is kept).
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.masks import rle_decode
from common.messages import Frame, ProposalSet
from services.segmenter.cells import warm_up as warm_up_cells
from services.segmenter.connect import SIGMA_C, SIGMA_D_M, SIGMA_S_DEG
from services.segmenter.jit import HAVE_NUMBA, njit
from services.segmenter.pixels import warm_up as warm_up_pixels
from services.segmenter.proposals import build_proposals
from services.segmenter.proposals import warm_up as warm_up_proposals


class SegmenterError(ValueError):
    """A frame the segmenter cannot work on; the message names the field and the value."""


class BudgetExceeded(RuntimeError):
    pass


# the low-relief settings measured in docs/BENCHMARKS.md (issue 13): 4 sigma of the plane's own cell scatter;
# the refined default since the fifth session (docs/FEATURES.md); NO_RELIEF is the stage off
LOW_RELIEF = {"relief_sigmas": 4.0, "support_keep_layers": True}
NO_RELIEF = {"relief_sigmas": 0.0, "support_keep_layers": False}
WARM_UP_BUDGET_MS = 600_000.0  # the start-up frame compiles kernels: no budget


class SegmenterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    method: Literal["paper", "refined", "dbscan"] = "refined"

    # cells ("voxels"): s x s pixel blocks about cell_size_m wide at the frame's median depth
    cell_size_m: float = Field(0.01, gt=0, description="voxel / cell size")
    block_px: int = Field(0, ge=0, le=64, description="fixed cell side in pixels; 0 = from cell_size_m")
    min_block_px: int = Field(2, ge=1, le=64)
    max_block_px: int = Field(12, ge=1, le=64)
    min_block_valid_share: float = Field(0.5, gt=0, le=1, description="share of a cell's pixels with depth")
    max_block_depth_std_m: float = Field(
        0.01, gt=0, description="cells with more depth spread are mixed (paper)"
    )
    min_depth_m: float = Field(0.1, ge=0)
    max_depth_m: float = Field(5.0, gt=0)

    # the paper's connectability thresholds (services/segmenter/connect.py)
    distance_threshold_m: float = Field(SIGMA_D_M, gt=0, description="sigma_d")
    normal_angle_deg: float = Field(SIGMA_S_DEG, gt=0, le=180, description="sigma_s: angle between normals")
    intensity_threshold: float = Field(SIGMA_C, ge=0, description="sigma_c: intensity difference, 0-255")

    # refined mode
    normal_step_blocks: int = Field(1, ge=1, le=4, description="baseline of the normal differences")
    normal_smoothing_blocks: int = Field(2, ge=0, le=5, description="box-filter radius on normals")
    convex_max_angle_deg: float = Field(90.0, ge=0, le=180, description="convex creases connect up to this")
    convexity_sanity: float = Field(
        0.5,
        ge=0,
        le=1,
        description="convex if (p2-p1).(n2-n1) > this x |p2-p1| |n2-n1| (crossing the crease)",
    )
    colour_max_angle_deg: float = Field(30.0, ge=0, le=180, description="colour-only links up to this angle")
    colour_cut_threshold: float = Field(
        0.0, ge=0, description="cut any edge with a larger intensity step; 0=off"
    )
    colour_split: float = Field(
        0.0,
        ge=0,
        description="cut links across a chromaticity step above this (services/segmenter/colour.py); 0=off",
    )
    grazing_steps: float = Field(
        2.0,
        ge=0,
        description="dot patterns: C_d and normals accept steps up to this x sigma_d between alike ones; <=1 off",
    )
    merge_fragments: bool = True
    refined_block_depth_std_m: float = Field(0.02, gt=0, description="the mixed-cell limit in refined mode")
    support_filter: bool = Field(True, description="keep clusters standing on the largest plane (refined)")
    support_max_gap_m: float = Field(0.25, gt=0, description="a cluster's lowest point at most this above it")
    support_touch_m: float = Field(0.03, gt=0, description="the support is the plane most clusters touch so")
    support_rise_m: float = Field(
        0.01, ge=0, description="... and rise from (mean height above their lowest)"
    )
    stripe_width_cells: float = Field(2.0, ge=0, description="dot patterns: drop stripes this thin; 0 = off")
    stripe_min_cells: float = Field(6.0, ge=1, description="... and at least this long (cells)")
    remnant_spread: float = Field(
        1.5,
        ge=0,
        description="dot patterns: drop clusters within this x plane_distance_m of removed planes; 0=off",
    )
    remnant_corner_share: float = Field(
        0.2, gt=0, le=1, description="... a crease: this share by each of two"
    )
    fragment_points: int = Field(
        400, ge=0, description="clusters below this (pixels) merge into a touching neighbour"
    )
    fragment_extent_m: float = Field(
        0.08, ge=0, description="... and so do clusters whose largest side is below this"
    )
    flat_links_only: bool = Field(True, description="the shape cue links only cells that are not on a crease")

    # RANSAC plane removal
    plane_distance_m: float = Field(0.01, gt=0, description="inlier distance")
    plane_normal_angle_deg: float = Field(25.0, gt=0, le=90, description="inlier normal agreement")
    plane_min_share: float = Field(0.12, gt=0, le=1, description="remove planes while one holds this share")
    max_planes: int = Field(3, ge=0, le=20)
    ransac_iterations: int = Field(64, ge=1, le=100000)
    ransac_sample_points: int = Field(600, ge=10)
    ransac_refits: int = Field(1, ge=0, le=5, description="least-squares refits of the best hypothesis")
    # support planes (refined): walls, floors and boards smaller than plane_min_share (services/segmenter/planes.py)
    support_planes: int = Field(4, ge=0, le=20, description="bounding planes removed beyond max_planes")
    support_plane_min_share: float = Field(0.02, gt=0, le=1, description="a support plane holds this share")
    support_min_extent_m: float = Field(0.3, ge=0, description="... and spans at least this")
    support_min_width_m: float = Field(0.1, ge=0, description="a flat cluster this wide both ways is support")
    support_flat_rms_m: float = Field(
        0.006, ge=0, description="... if flatter than this (RMS off its plane); 0 = keep flat clusters"
    )
    support_strip_width_m: float = Field(
        0.03, ge=0, description="... and so is a long strip narrower than this"
    )
    support_max_behind_share: float = Field(
        0.1, ge=0, le=1, description="... with at most this share of the other cells behind it"
    )
    support_behind_max_m: float = Field(0.25, gt=0.03, description="... and lie at most this far behind it")
    support_front_share: float = Field(
        0.1, ge=0, le=1, description="... if at most this share of that plane lies before the candidate"
    )
    support_layer_ring: float = Field(
        0.4, ge=0, le=1, description="... and that plane is this share around it"
    )
    support_wall_extent_m: float = Field(0.4, ge=0, description="... or if its main piece spans this")
    support_band_width_m: float = Field(0.05, ge=0, description="a support plane's main piece is this wide")
    support_layer_m: float = Field(
        0.04,
        ge=0,
        description="a candidate this close in front of a parallel removed plane lies on it; 0=off",
    )
    support_keep_layers: bool = Field(True, description="flat plates lying on a parallel removed plane stay")
    support_parallel_deg: float = Field(
        30.0, gt=0, le=90, description="removed planes within this angle count as behind a candidate"
    )
    # a plane under another (a shelf's front face under its board): its inliers above the other are an object
    # standing there, flush with the face (planes.py's release_over)
    over_release_m: float = Field(
        0.02, ge=0, description="cells this far above a plane that most of their plane lies under; 0 = off"
    )
    over_under_share: float = Field(0.75, gt=0, le=1, description="... 'most': this share of its inliers")
    two_colour_min: float = Field(
        0.08,
        ge=0,
        description="dot patterns: split clusters of two tight colours this far apart (appearance.py); 0 = off",
    )
    two_colour_cells: int = Field(12, ge=1, description="... each part at least this many cells")
    two_colour_step_m: float = Field(0.03, ge=0, description="... one part this much higher over the support")
    over_edge_cells: int = Field(8, ge=0, description="... that it meets along this many cells")
    over_edge_drop_m: float = Field(0.1, ge=0, description="... at most this far under it")
    over_up_deg: float = Field(
        45.0, gt=0, le=90, description="... if that plane faces up: its normal this close to the image's up"
    )
    # low relief (refined): cells the planes took that rise above the plane's own scatter (relief.py): chains,
    # cloth and plates on the table. A group reaching a tall object's foot stays with the table (it cut
    # fragments off pipe joints and gloves that the GP labelled chains: docs/FEATURES.md, fourth session)
    relief_sigmas: float = Field(
        4.0, ge=0, description="come back above this x the plane cells' sigma; 0 = off"
    )
    relief_min_m: float = Field(0.002, ge=0, description="... and at least this high")
    relief_tall_m: float = Field(
        0.025, gt=0, description="... and touch no cell higher than this above the plane"
    )
    relief_min_cells: int = Field(
        3, ge=1, description="... in 8-connected groups of at least this many cells"
    )
    # colour relief (refined): what the planes took that differs from them in chromaticity (appearance.py)
    colour_relief_sigmas: float = Field(
        4.0, ge=0, description="come back beyond this x the plane cells' chromaticity sigma; 0 = off"
    )
    colour_relief_min: float = Field(0.05, ge=0, description="... and at least this far in chromaticity")
    colour_relief_min_cells: int = Field(8, ge=1, description="... in 8-connected groups of this many cells")
    colour_trim_min: float = Field(
        0.03, ge=0, description="their objects' pixels this close to the plane's chromaticity are plane"
    )
    colour_relief_ring: float = Field(
        0.25, ge=0, le=1, description="... with this share of the cells around them of the plane's colour"
    )
    relief_keep_share: float = Field(
        0.5, gt=0, le=1, description="clusters with this share of such cells are no plane's remnant"
    )
    # sparse depth (refined): cells accept support relative to the frame's density (services/segmenter/sparse.py)
    sparse_support: bool = Field(True, description="scale min_block_valid_share by the frame's depth density")
    dense_share: float = Field(0.8, gt=0, le=1, description="frames at least this dense keep the fixed rule")
    sparse_fill_px: int = Field(3, ge=0, le=16, description="labels grow this far into pixels without depth")
    sparse_close_px: int = Field(
        9, ge=0, le=63, description="... and masks close gaps this wide (hole_close_px)"
    )
    sparse_guided_px: int = Field(
        0, ge=0, le=16, description="... and this much further short of colour edges"
    )
    sparse_edge_step: float = Field(
        24.0, ge=0, description="... a colour edge: a channel step above this in 3x3"
    )

    # cluster size limits
    min_cluster_points: int = Field(150, ge=1, description="pixels with depth")
    max_cluster_points: int = Field(2_000_000, ge=1)
    min_extent_m: float = Field(0.02, ge=0, description="largest side at least this")
    max_extent_m: float = Field(0.8, gt=0, description="largest side at most this")
    max_proposals: int = Field(100, ge=1, le=65000)

    # outputs
    crop_size: int = Field(224, ge=8, le=2048)
    crop_margin: float = Field(0.1, ge=0, le=2, description="context around the box, share of its side")
    max_points_per_proposal: int = Field(2000, ge=1)
    hole_close_px: int = Field(5, ge=0, le=63, description="closing kernel for small mask holes")

    # dbscan baseline
    dbscan_voxel_m: float = Field(0.01, gt=0)
    dbscan_min_points: int = Field(5, ge=1)
    dbscan_plane_sample: int = Field(50000, ge=100, description="points the baseline's plane RANSAC sees")

    compiled: bool = Field(True, description="use the numba edge kernel when numba is installed")
    keep_cells: bool = Field(False, description="keep per-cell arrays in the block result (inspection)")
    time_budget_ms: float = Field(1000.0, gt=0, description="per frame; past it the frame is a timeout")
    timeout_retries: int = Field(
        1, ge=0, le=3, description="a timed-out frame is tried again this many times (a one-off stall)"
    )
    seed: int = 0

    @model_validator(mode="after")
    def _check(self) -> SegmenterConfig:
        if self.min_block_px > self.max_block_px:
            raise ValueError(f"min_block_px={self.min_block_px} is above max_block_px={self.max_block_px}")
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError(f"min_depth_m={self.min_depth_m} must be below max_depth_m={self.max_depth_m}")
        if self.min_extent_m >= self.max_extent_m:
            raise ValueError(
                f"min_extent_m={self.min_extent_m} must be below max_extent_m={self.max_extent_m}"
            )
        return self

    def block_depth_std(self) -> float:
        return self.refined_block_depth_std_m if self.method == "refined" else self.max_block_depth_std_m

    @classmethod
    def paper(cls, **kw) -> SegmenterConfig:
        return cls(method="paper", **kw)

    @classmethod
    def low_relief(cls, **kw) -> SegmenterConfig:
        """The refined method with the low-relief stage on (chains, cloth and plates lying on the table)."""
        return cls(**(LOW_RELIEF | kw))

    @classmethod
    def without_relief(cls, **kw) -> SegmenterConfig:
        """The refined method as before the low-relief stage: the planes keep every cell within their inlier
        distance."""
        return cls(**(NO_RELIEF | kw))


class Clock:
    """Stage timer with a deadline: `lap()` returns ms since the last lap and raises past the budget."""

    def __init__(self, budget_ms: float):
        self.t0 = self.last = time.perf_counter()
        self.budget_s = budget_ms / 1000.0

    def lap(self) -> float:
        now = time.perf_counter()
        dt = (now - self.last) * 1000.0
        self.last = now
        self.check()
        return dt

    def check(self) -> None:
        if time.perf_counter() - self.t0 > self.budget_s:
            raise BudgetExceeded(f"time budget of {self.budget_s * 1000:.0f} ms exceeded")

    def total(self) -> float:
        return (time.perf_counter() - self.t0) * 1000.0


def _metres_kernel(depth, scale, z, valid):
    """z = float32(depth) * scale and valid = z > 0 in one pass (uint16 depth)."""
    for i in range(depth.shape[0]):
        for j in range(depth.shape[1]):
            v = np.float32(depth[i, j]) * scale
            z[i, j] = v
            valid[i, j] = v > 0


_metres_kernel = njit(_metres_kernel)


def validate_frame(frame: Frame, compiled: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check a frame; returns (rgb uint8, depth in metres float32 with 0 = no reading, valid mask)."""
    color, depth = frame.color, frame.depth
    if not isinstance(color, np.ndarray) or color.ndim != 3 or color.shape[2] != 3:
        raise SegmenterError(f"color: expected an (H, W, 3) array, got shape {getattr(color, 'shape', None)}")
    if color.dtype != np.uint8:
        raise SegmenterError(f"color: expected uint8, got {color.dtype}")
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise SegmenterError(f"depth: expected an (H, W) array, got shape {getattr(depth, 'shape', None)}")
    if depth.shape != color.shape[:2]:
        raise SegmenterError(
            f"depth: size {depth.shape[1]}x{depth.shape[0]} does not match color {color.shape[1]}x{color.shape[0]}"
        )
    h, w = depth.shape
    if h < 8 or w < 8:
        raise SegmenterError(f"depth: image {w}x{h} is too small (need at least 8x8)")
    intr = frame.intrinsics
    if (intr.width, intr.height) != (w, h):
        raise SegmenterError(f"intrinsics: size {intr.width}x{intr.height} does not match the image {w}x{h}")
    # a pinhole with a field of view between about 1 and 170 degrees, principal point near the image
    for name, f, size in (("fx", intr.fx, w), ("fy", intr.fy, h)):
        if not (
            np.isfinite(f)
            and size / (2 * np.tan(np.deg2rad(85))) <= f <= size / (2 * np.tan(np.deg2rad(0.5)))
        ):
            raise SegmenterError(f"intrinsics.{name}: {f} is not a plausible focal length for {size} pixels")
    if not 0.2 <= intr.fx / intr.fy <= 5:
        raise SegmenterError(f"intrinsics: fx/fy = {intr.fx / intr.fy:.3g} is implausible")
    if not (-w <= intr.cx <= 2 * w and -h <= intr.cy <= 2 * h):
        raise SegmenterError(
            f"intrinsics: principal point ({intr.cx}, {intr.cy}) is far outside the {w}x{h} image"
        )
    if not (1e-6 <= frame.depth_scale <= 10):
        raise SegmenterError(f"depth_scale: {frame.depth_scale} m per unit is implausible")
    if depth.dtype == np.uint16 and compiled and HAVE_NUMBA:
        z, valid = np.empty(depth.shape, np.float32), np.empty(depth.shape, bool)
        _metres_kernel(np.ascontiguousarray(depth), np.float32(frame.depth_scale), z, valid)
        return color, z, valid
    if depth.dtype == np.uint16:
        z = depth.astype(np.float32) * np.float32(frame.depth_scale)
    elif depth.dtype.kind in "fiu":
        z = depth.astype(np.float32) * np.float32(frame.depth_scale)
        z[~np.isfinite(z) | (z < 0)] = 0  # NaN / inf / negative readings are "no reading"
    else:
        raise SegmenterError(f"depth: expected uint16 (or a numeric array), got {depth.dtype}")
    return color, z, z > 0


def labels_from_proposals(pset: ProposalSet) -> np.ndarray:
    """(H, W) int32 instance map from a ProposalSet (proposal index + 1; later proposals never overwrite)."""
    h, w = pset.image_size
    out = np.zeros((h, w), np.int32)
    for p in pset.proposals:
        m = rle_decode(p.mask) & (out == 0)
        out[m] = p.index + 1
    return out


def _size_of(k: object) -> tuple[int, int] | None:
    return (getattr(k, "height", None), getattr(k, "width", None))  # type: ignore[return-value]


class Segmenter:
    """Stateless per frame apart from counters; safe to call from one thread."""

    def __init__(self, config: SegmenterConfig | None = None, warm_up: bool = True):
        self.config = config or SegmenterConfig()
        self.counters = {"frames": 0, "ok": 0, "empty": 0, "error": 0, "timeout": 0, "retried": 0}
        if warm_up and self.config.compiled:  # (the proposal kernels serve the dbscan baseline too)
            from services.segmenter.conditional import warm_up_kernels

            warm_up_kernels()  # compile (or load from numba's cache) before the first frame's budget starts
            warm_up_proposals()
            warm_up_cells()
            warm_up_pixels()
            d = np.ones((2, 2), np.uint16)
            _metres_kernel(d, np.float32(1), np.empty((2, 2), np.float32), np.empty((2, 2), bool))
            self._warm_up_frame()

    def _warm_up_frame(self) -> None:
        """One synthetic tabletop through every stage, without a budget and not counted (services/segmenter/
        warmup.py: the specialisations the tiny-input warm-ups miss)."""
        from services.segmenter.warmup import warm_up_frame

        self._attempt(warm_up_frame(), WARM_UP_BUDGET_MS)

    def process(self, frame: Frame) -> ProposalSet:
        """The frame's ProposalSet; a timeout is tried again up to `timeout_retries` times, since its usual
        cause is not the frame (a kernel compiled on first use, a stall of a loaded machine) and a timed-out
        frame's objects are lost to the labeler's pool."""
        self.counters["frames"] += 1
        pset = self._attempt(frame)
        for _ in range(self.config.timeout_retries):
            if pset.status != "timeout":
                break
            self.counters["retried"] += 1
            pset = self._attempt(frame)
        self.counters[pset.status] += 1
        return pset

    def _attempt(self, frame: Frame, budget_ms: float | None = None) -> ProposalSet:
        """One try at the frame within `budget_ms` (default: the config's), not counted."""
        cfg = self.config
        clock = Clock(cfg.time_budget_ms if budget_ms is None else budget_ms)
        try:
            shape = tuple(int(x) for x in np.shape(frame.depth)[:2])
            image_size = shape if len(shape) == 2 else (0, 0)
        except Exception:  # noqa: BLE001
            image_size = (0, 0)
        pset = ProposalSet(
            camera_id=frame.camera_id,
            seq=frame.seq,
            frame_stamp=frame.stamp,
            video=frame.video,
            frame_index=frame.frame_index,
            image_size=image_size,
            # intrinsics that disagree with the depth image are the error below, not part of the set
            intrinsics=frame.intrinsics if _size_of(frame.intrinsics) == image_size else None,
            pose=frame.pose,
            depth_scale=frame.depth_scale,
            method=cfg.method,
        )
        timings: dict[str, float] = {}
        try:
            color, z, valid = validate_frame(frame, cfg.compiled)
            timings["validate"] = clock.lap()
            if not valid.any():
                return self._finish(pset, "empty", "depth: no valid reading in the frame", timings, clock)
            rng = np.random.default_rng([cfg.seed, frame.seq])
            intr = frame.intrinsics
            if cfg.method == "dbscan":
                from services.segmenter.baseline import segment_dbscan

                labels, info = segment_dbscan(z, valid, intr, cfg, clock)
                slices = None
                timings.update(info.pop("timings_ms"))
            else:
                from services.segmenter.conditional import segment_blocks

                res = segment_blocks(z, valid, color, intr.fx, intr.fy, intr.cx, intr.cy, cfg, rng, clock)
                labels, slices = res.labels, res.slices
                if res.hole_close_px is not None and res.hole_close_px != cfg.hole_close_px:
                    cfg = cfg.model_copy(update={"hole_close_px": res.hole_close_px})  # (sparse depth)
                timings.update(res.timings_ms)
                info = {"planes": len(res.planes), "truncated": res.num_truncated, "block_px": res.block}
            pset.proposals = build_proposals(labels, frame, z, cfg, clock, rng, slices)
            timings["proposals"] = clock.lap()
            msg = ""
            if info.get("truncated"):
                msg = f"kept the {cfg.max_proposals} largest clusters, {info['truncated']} more over max_proposals"
            status = "ok" if pset.proposals else "empty"
            if status == "empty" and not msg:
                msg = f"no cluster within the size limits ({info.get('planes', 0)} planes removed)"
            return self._finish(pset, status, msg, timings, clock)
        except BudgetExceeded as e:
            pset.proposals = []
            return self._finish(pset, "timeout", str(e), timings, clock)
        except SegmenterError as e:
            return self._finish(pset, "error", str(e), timings, clock)
        except Exception as e:  # noqa: BLE001  (the service must survive any frame)
            return self._finish(pset, "error", f"{type(e).__name__}: {e}", timings, clock)

    def _finish(self, pset: ProposalSet, status: str, msg: str, timings: dict, clock: Clock) -> ProposalSet:
        timings["total"] = clock.total()
        pset.timings_ms = {k: round(float(v), 3) for k, v in timings.items()}
        pset.status = status
        pset.error = msg
        return pset
