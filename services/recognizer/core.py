"""Recognizer core: ProposalSet -> SemanticResult, the labeler's feature API, and model slots for hot swap.

Pure torch / numpy (no bus). The node feeds it ProposalSets and FeatureRequests and stages new models; a staged
model becomes active at the start of the next `recognize` / `features` call, so a swap always falls between two
frames (a frame is one batch unless it has more than `batch_size` proposals) and every frame is classified by
exactly one model version. Loading happens off the caller's thread (`load_slot` in the node's loader thread).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from common.categories import CATEGORIES
from common.masks import rle_pixels
from common.messages import Proposal, ProposalResult, ProposalSet, SemanticResult
from common.model.checkpoint import import_torchvision_vgg16, load_checkpoint
from common.model.nets import TwoStreamNet, build_model, fuse_conv_bn_
from common.model.preprocess import check_crops, prepare_batch
from common.tracks import DEFAULT_MAX_GAP_FRAMES, FUSION_RADIUS_M, StreamTracks

DEFAULT_VERSION_UNTRAINED = "default-untrained"
DEFAULT_VERSION_IMAGENET = "default-imagenet"  # paper arch with an imported ImageNet VGG16 RGB-Net


@dataclass
class RecognizerConfig:
    arch: Literal["paper", "lite"] = "lite"
    device: str = "cpu"  # "cpu", "cuda", "cuda:1", or "auto" (cuda when available)
    batch_size: int = 32  # crops per forward pass
    num_threads: int = 1  # torch intra-op threads (0: torch default); 1 is fastest when services share cores
    seed: int = 0  # for the default (untrained) model's weights
    classes: list[str] = field(default_factory=lambda: list(CATEGORIES))
    input_size: int = 0  # 0: the arch's default (224 paper, 64 lite)
    checkpoint: str = ""  # a weaksight checkpoint to start from instead of the default model
    imagenet_vgg16_path: str = ""  # torchvision-layout VGG16 state_dict for the default paper RGB-Net
    half: bool = False  # fp16 inference (CUDA only)
    min_mask_pixels: int = 1  # a proposal whose mask covers fewer pixels is unusable ("empty mask")
    label_map: bool = True  # build the pixel-wise label / confidence maps
    cloud: bool = False  # build the (N, 5) semantic point cloud from proposal.points
    max_cloud_points: int = 2000  # per proposal; more are subsampled with a fixed stride
    # temporal fusion: a proposal's probabilities are the mean over every view of its object so far (the
    # object tracked by world centroid, common/tracks.py); needs the set's pose, else per-frame
    track_fusion: bool = True
    track_radius_m: float = FUSION_RADIUS_M
    track_max_gap_frames: int = DEFAULT_MAX_GAP_FRAMES

    def __post_init__(self) -> None:
        if self.arch not in ("paper", "lite"):
            raise ValueError(f"recognizer.arch: expected 'paper' or 'lite', got {self.arch!r}")
        if self.batch_size < 1:
            raise ValueError(f"recognizer.batch_size: must be >= 1, got {self.batch_size}")
        if self.min_mask_pixels < 1:
            raise ValueError(f"recognizer.min_mask_pixels: must be >= 1, got {self.min_mask_pixels}")
        if not self.classes:
            raise ValueError("recognizer.classes: need at least one class")
        if not self.track_radius_m > 0:
            raise ValueError(f"recognizer.track_radius_m: must be > 0, got {self.track_radius_m}")
        if self.track_max_gap_frames < 1:
            raise ValueError(
                f"recognizer.track_max_gap_frames: must be >= 1, got {self.track_max_gap_frames}"
            )

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> RecognizerConfig:
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"recognizer config: unknown keys {unknown}; known: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ModelSlot:
    """One loaded model version and what a SemanticResult says about it."""

    model: TwoStreamNet
    version: str
    is_default: bool
    meta: dict[str, Any] = field(default_factory=dict)
    loaded_at: float = field(default_factory=time.time)

    @property
    def classes(self) -> list[str]:
        return list(self.model.classes)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"recognizer.device: {name!r} requested but CUDA is not available")
    return dev


def unusable_reason(p: Proposal, image_size: tuple[int, int], min_mask_pixels: int) -> str:
    """Why proposal `p` cannot be classified, or '' when it can."""
    h, w = image_size
    if tuple(p.mask.size) != (h, w):
        return f"mask size {tuple(p.mask.size)} != image size {(h, w)}"
    counts = np.asarray(p.mask.counts)
    if counts.size and int(counts.astype(np.int64).sum()) != h * w:
        return f"mask runs sum to {int(counts.astype(np.int64).sum())}, expected {h * w}"
    area = int(counts[1::2].astype(np.int64).sum()) if counts.size else 0
    if area < min_mask_pixels:
        return f"empty mask ({area} pixels < {min_mask_pixels})"
    x0, y0, x1, y1 = p.box
    if x1 <= x0 or y1 <= y0:
        return f"zero-size box {tuple(p.box)}"
    rgb, depth = p.rgb_crop, p.depth_crop
    if not isinstance(rgb, np.ndarray) or rgb.size == 0:
        return f"zero-size rgb_crop {getattr(rgb, 'shape', None)}"
    if not isinstance(depth, np.ndarray) or depth.size == 0:
        return f"zero-size depth_crop {getattr(depth, 'shape', None)}"
    if rgb.dtype != np.uint8:
        return f"rgb_crop dtype {rgb.dtype}, expected uint8"
    if depth.dtype != np.uint16:
        return f"depth_crop dtype {depth.dtype}, expected uint16"
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] != rgb.shape[1]:
        return f"rgb_crop shape {rgb.shape}, expected (S, S, 3)"
    if depth.shape != rgb.shape[:2]:
        return f"depth_crop shape {depth.shape}, expected {rgb.shape[:2]} as rgb_crop"
    if not rgb.any() and not depth.any():
        return "blank crop (no colour and no depth reading)"
    return ""


class Recognizer:
    """Runs the active model on proposal crops; holds the active, staged and previous model versions."""

    def __init__(self, config: RecognizerConfig | dict[str, Any] | None = None):
        self.config = config if isinstance(config, RecognizerConfig) else RecognizerConfig.from_dict(config)
        self.device = resolve_device(self.config.device)
        if self.config.num_threads > 0:
            torch.set_num_threads(self.config.num_threads)
        self._lock = threading.Lock()
        self._staged: ModelSlot | None = None
        self.previous: ModelSlot | None = None
        if self.config.checkpoint:
            self.active = self.load_slot(self.config.checkpoint)
        else:
            self.active = self.default_slot()
        self.counters: dict[str, int] = {"frames": 0, "proposals": 0, "unusable": 0, "swaps": 0, "fused": 0}
        self._tracks = StreamTracks(self.config.track_radius_m, self.config.track_max_gap_frames)
        self._tracks_lock = threading.Lock()

    # ------------------------------------------------------------------------------------------ models

    def default_slot(self) -> ModelSlot:
        """The model used before any trained model exists: Xavier weights from `seed` (+ ImageNet RGB-Net)."""
        cfg = self.config
        torch.manual_seed(cfg.seed)
        model = build_model(cfg.arch, cfg.classes, input_size=cfg.input_size or None)
        version, rgb_init = DEFAULT_VERSION_UNTRAINED, "random"
        if cfg.imagenet_vgg16_path:
            if cfg.arch != "paper":
                raise ValueError("recognizer.imagenet_vgg16_path: only the 'paper' arch has a VGG16 RGB-Net")
            import_torchvision_vgg16(model, cfg.imagenet_vgg16_path)
            version, rgb_init = DEFAULT_VERSION_IMAGENET, "imagenet"
        meta = {"version": version, "rgb_init": rgb_init, "seed": cfg.seed, "arch": cfg.arch}
        return ModelSlot(self._prepare(model), version, True, meta)

    def _prepare(self, model: TwoStreamNet) -> TwoStreamNet:
        model = model.to(self.device).eval()
        if self.config.half and self.device.type == "cuda":
            model = model.half()
        # inference only from here: BatchNorm folded into the convs, NHWC weights (faster convolutions on
        # CPU, and tensor cores on CUDA); outputs equal to float rounding. Lite net, 6 crops, one core:
        # ~15-20% less time (measured, bench recognizer)
        return fuse_conv_bn_(model).to(memory_format=torch.channels_last)

    def load_slot(
        self, source: str | Path | bytes, version: str | None = None, warmup: bool = True
    ) -> ModelSlot:
        """Load a weaksight checkpoint into a new slot (not yet active); runs one warm-up batch."""
        model, meta = load_checkpoint(source, map_location="cpu")
        version = (
            version
            or str(meta.get("version") or "")
            or (Path(source).stem if isinstance(source, str | Path) else "")
        )
        if not version:
            raise ValueError("model version: the checkpoint has no meta.version and none was given")
        # a pretrained-only checkpoint (no fine-tuning on the user's classes) still counts as the default model
        is_default = bool(meta.get("is_default", "pretrain" in str(meta.get("kind", ""))))
        slot = ModelSlot(self._prepare(model), version, is_default, meta)
        if warmup:
            self._warmup(slot.model)
        return slot

    def _warmup(self, model: TwoStreamNet) -> None:
        n = model.input_size
        dtype = next(model.parameters()).dtype
        with torch.inference_mode():
            model(
                torch.zeros(1, 3, n, n, device=self.device, dtype=dtype),
                torch.zeros(1, 1, n, n, device=self.device, dtype=dtype),
            )

    def stage(self, slot: ModelSlot) -> None:
        """Make `slot` active at the start of the next recognize / features call (between two batches)."""
        with self._lock:
            self._staged = slot

    def activate(self, slot: ModelSlot) -> None:
        with self._lock:
            self._staged = None
            if slot is not self.active:
                self.previous, self.active = self.active, slot
                self.counters["swaps"] = self.counters.get("swaps", 0) + 1

    def rollback(self) -> ModelSlot:
        """Return to the previous version (staged: takes effect at the next batch). Raises when there is none."""
        with self._lock:
            prev = self.previous
        if prev is None:
            raise ValueError("rollback: no previous model version to return to")
        self.stage(prev)
        return prev

    def _current(self) -> ModelSlot:
        with self._lock:
            staged, self._staged = self._staged, None
        if staged is not None:
            self.activate(staged)
        return self.active

    @property
    def model_version(self) -> str:
        return self.active.version

    # ------------------------------------------------------------------------------------------ inference

    def _forward(
        self,
        model: TwoStreamNet,
        rgb: np.ndarray,
        depth: np.ndarray,
        depth_scale: float,
        feats: bool,
        between: Callable[[], None] | None = None,
    ):
        dtype = next(model.parameters()).dtype
        outs = []
        bs = self.config.batch_size
        with torch.inference_mode():
            for i in range(0, len(rgb), bs):
                if between is not None:
                    between()
                r, d = prepare_batch(rgb[i : i + bs], depth[i : i + bs], depth_scale, model.input_size)
                r = r.to(self.device, dtype, non_blocking=True)
                d = d.to(self.device, dtype, non_blocking=True)
                if feats:
                    f_rgb, f_d = model.features(r, d)
                    outs.append(torch.cat([f_rgb, f_d], dim=1).to(torch.float16).cpu().numpy())
                else:
                    outs.append(torch.softmax(model(r, d).float(), dim=1).cpu().numpy())
        return np.concatenate(outs, axis=0)

    def features(self, rgb_crops: np.ndarray, depth_crops: np.ndarray, depth_scale: float) -> np.ndarray:
        """[fc7_RGB, fc7_D] per crop: (B, d_rgb + d_d) float16 (8192-d for the paper nets)."""
        check_crops(rgb_crops, depth_crops)
        model = self._current().model
        if len(rgb_crops) == 0:
            return np.zeros((0, sum(model.feature_dims)), np.float16)
        return self._forward(model, rgb_crops, depth_crops, depth_scale, feats=True)

    def features_with_version(
        self,
        rgb_crops: np.ndarray,
        depth_crops: np.ndarray,
        depth_scale: float,
        between: Callable[[], None] | None = None,
    ) -> tuple[np.ndarray, str, tuple[int, int]]:
        """features() plus the model version and block dims it used (one snapshot, safe across a swap).
        `between` is called before each batch of `batch_size` crops (the node's LiveFirst.wait)."""
        check_crops(rgb_crops, depth_crops)
        slot = self._current()
        dims = slot.model.feature_dims
        if len(rgb_crops) == 0:
            return np.zeros((0, sum(dims)), np.float16), slot.version, dims
        out = self._forward(slot.model, rgb_crops, depth_crops, depth_scale, feats=True, between=between)
        return out, slot.version, dims

    def classify_crops(
        self, rgb_crops: np.ndarray, depth_crops: np.ndarray, depth_scale: float
    ) -> np.ndarray:
        """Fused softmax probabilities (B, C) for crops of one size."""
        check_crops(rgb_crops, depth_crops)
        return self._forward(self._current().model, rgb_crops, depth_crops, depth_scale, feats=False)

    def recognize(self, pset: ProposalSet) -> SemanticResult:
        t0 = time.perf_counter()
        slot = self._current()
        cfg = self.config
        h, w = pset.image_size
        classes = slot.classes
        results: list[ProposalResult] = []
        usable: list[int] = []
        for i, p in enumerate(pset.proposals):
            reason = unusable_reason(p, (h, w), cfg.min_mask_pixels)
            results.append(
                ProposalResult(
                    proposal_id=p.proposal_id,
                    index=p.index,
                    usable=not reason,
                    reason=reason,
                    box=tuple(p.box),
                )
            )
            if not reason:
                usable.append(i)

        # group by crop size (the segmenter normally uses one size), batches inside _forward
        t1 = time.perf_counter()
        by_size: dict[int, list[int]] = {}
        for i in usable:
            by_size.setdefault(pset.proposals[i].rgb_crop.shape[0], []).append(i)
        order: list[int] = []
        parts: list[np.ndarray] = []
        for idx in by_size.values():
            rgb = np.stack([pset.proposals[i].rgb_crop for i in idx])
            depth = np.stack([pset.proposals[i].depth_crop for i in idx])
            parts.append(self._forward(slot.model, rgb, depth, pset.depth_scale, feats=False))
            order.extend(idx)
        if order:
            probs = np.concatenate(parts)
            fused, track_ids, views = self._fuse(pset, slot.version, order, probs)
            for j, i in enumerate(order):
                pr = fused[j]
                k = int(np.argmax(pr))
                r = results[i]
                r.class_index, r.class_name, r.probability = k, classes[k], float(pr[k])
                r.probabilities = [float(v) for v in pr]
                if track_ids[j] >= 0:
                    r.frame_probabilities = [float(v) for v in probs[j]]
                    r.track_id, r.views = int(track_ids[j]), int(views[j])
        t2 = time.perf_counter()

        label_map = confidence_map = cloud = None
        if cfg.label_map:
            label_map, confidence_map = self._maps(pset, results, usable, (h, w))
        if cfg.cloud:
            cloud = self._cloud(pset, results, usable)
        t3 = time.perf_counter()

        n_bad = len(results) - len(usable)
        self.counters["frames"] += 1
        self.counters["proposals"] += len(results)
        self.counters["unusable"] += n_bad
        return SemanticResult(
            camera_id=pset.camera_id,
            seq=pset.seq,
            frame_stamp=pset.frame_stamp or pset.stamp,
            video=pset.video,
            frame_index=pset.frame_index,
            model_version=slot.version,
            model_is_default=slot.is_default,
            classes=classes,
            results=results,
            label_map=label_map,
            confidence_map=confidence_map,
            cloud=cloud,
            timings_ms={
                "validate": (t1 - t0) * 1e3,
                "classify": (t2 - t1) * 1e3,
                "maps": (t3 - t2) * 1e3,
                "total": (t3 - t0) * 1e3,
            },
        )

    def _fuse(
        self, pset: ProposalSet, version: str, order: list[int], probs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Track-fused probabilities (m, C), track ids (m,) (-1: not tracked) and views (m,) of `order`."""
        pose = pset.pose if self.config.track_fusion else None
        centroids = np.array([pset.proposals[i].centroid for i in order], np.float64)
        with self._tracks_lock:  # a new video or a new model starts a fresh memory
            ids, fused, views = self._tracks.update(
                pset.camera_id, (pset.video, version), centroids, pose, probs
            )
            self.counters["fused"] += int((views > 1).sum())
        return fused, ids, views

    @staticmethod
    def _maps(
        pset: ProposalSet, results: list[ProposalResult], usable: list[int], hw: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Label map (0 background, k = classes[k-1]) and confidence map; higher-confidence proposals win overlaps."""
        h, w = hw
        labels = np.zeros(h * w, np.uint8)  # row-major, painted straight from the column-major RLE runs
        conf = np.zeros(h * w, np.uint8)
        for i in sorted(
            usable, key=lambda i: results[i].probability
        ):  # ascending: the most confident paints last
            idx = rle_pixels(pset.proposals[i].mask)
            labels[idx] = min(results[i].class_index + 1, 255)
            conf[idx] = int(round(results[i].probability * 255))
        return labels.reshape(h, w), conf.reshape(h, w)

    def _cloud(self, pset: ProposalSet, results: list[ProposalResult], usable: list[int]) -> np.ndarray:
        """(N, 5) float32: x, y, z (world when the set has a pose, else camera), class k (1-based), probability."""
        parts = []
        for i in usable:
            pts = pset.proposals[i].points
            if pts is None or len(pts) == 0:
                continue
            pts = np.asarray(pts, np.float32).reshape(-1, 3)
            if len(pts) > self.config.max_cloud_points:
                pts = pts[:: int(np.ceil(len(pts) / self.config.max_cloud_points))]
            r = results[i]
            extra = np.tile(np.array([[r.class_index + 1, r.probability]], np.float32), (len(pts), 1))
            parts.append(np.hstack([pts, extra]))
        if not parts:
            return np.zeros((0, 5), np.float32)
        cloud = np.concatenate(parts)
        if pset.pose is not None:
            pose = np.asarray(pset.pose, np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"pose: expected a 4x4 camera-to-world matrix, got shape {pose.shape}")
            xyz = cloud[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
            cloud[:, :3] = xyz.astype(np.float32)
        return cloud
