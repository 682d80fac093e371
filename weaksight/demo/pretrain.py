"""The demo's stand-in for the paper's pretraining (ImageNet for the RGB-Net, ModelNet40 for the Depth-Net).

Neither dataset can be downloaded here, and pretraining on the ten target categories would leak labels the
weakly-supervised setting does not have. So, like the paper (ModelNet40's classes are not the industrial
ones), the Depth-Net is pretrained on virtual depth views of *other* CAD shapes: ten generic primitive
families (boxes, spheres, cylinders, cones, tori, ...) with random proportions, rendered by the paper's
virtual-camera pipeline (`synth.virtual_depth_views`); the RGB-Net on the trainer's procedural 2-D
renders (`rgb_init = "synthetic"`). The result is the recognizer's default model (`is_default`), the features
the GPC and the SVM baseline use, and the starting point of fine-tuning.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.categories import CATEGORIES

GENERIC_SHAPES = (
    "box",
    "sphere",
    "cylinder",
    "cone",
    "torus",
    "arrow",
    "icosahedron",
    "octahedron",
    "tetrahedron",
    "capsule",
)


def generic_mesh(kind: str, rng: np.random.Generator):
    """A primitive of the given family with random proportions (metres, object-sized)."""
    import open3d as o3d

    g = o3d.geometry.TriangleMesh
    s = rng.uniform(0.04, 0.15)
    if kind == "box":
        m = g.create_box(*(s * rng.uniform(0.3, 1.5, 3)))
    elif kind == "sphere":
        m = g.create_sphere(s / 2, resolution=20)
    elif kind == "cylinder":
        m = g.create_cylinder(s * rng.uniform(0.15, 0.5), s * rng.uniform(0.8, 2.5), resolution=24)
    elif kind == "cone":
        m = g.create_cone(s * rng.uniform(0.2, 0.6), s * rng.uniform(0.6, 2.0), resolution=24)
    elif kind == "torus":
        m = g.create_torus(s * 0.5, s * rng.uniform(0.05, 0.2), radial_resolution=24, tubular_resolution=12)
    elif kind == "arrow":
        m = g.create_arrow(s * 0.08, s * 0.16, s * rng.uniform(0.6, 1.2), s * 0.4)
    elif kind == "icosahedron":
        m = g.create_icosahedron(s / 2)
    elif kind == "octahedron":
        m = g.create_octahedron(s / 2)
    elif kind == "tetrahedron":
        m = g.create_tetrahedron(s / 2)
    elif kind == "capsule":
        m = g.create_cylinder(s * 0.25, s, resolution=20)
        for z in (-s / 2, s / 2):
            m += g.create_sphere(s * 0.25, resolution=16).translate((0, 0, z))
    else:
        raise ValueError(f"generic shape: unknown family {kind!r}")
    v = np.asarray(m.vertices) * rng.uniform(0.7, 1.3, 3)  # non-uniform scale: shapes vary within a family
    m.vertices = o3d.utility.Vector3dVector(v - v.mean(0))
    m.compute_vertex_normals()
    return m


def render_generic_views(out: Path, meshes_per_class: int, num_points: int, seed: int) -> Path:
    """views/<family>/<k>.npy in the trainer's views format; reused when already there."""
    from rich.progress import Progress

    from synth import virtual_depth_views

    rng = np.random.default_rng(seed)
    todo = [(k, i) for k in GENERIC_SHAPES for i in range(meshes_per_class)]
    with Progress() as prog:
        task = prog.add_task("virtual depth views", total=len(todo))
        for kind, i in todo:
            path = out / kind / f"{kind}_{i:03d}.npy"
            mesh = generic_mesh(kind, rng)  # drawn even when cached, so the stream of shapes stays the same
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                views = virtual_depth_views(mesh, num_points=num_points, seed=seed + i)
                np.save(path, views.astype(np.float32))
            prog.advance(task)
    return out


OFFLINE_BUDGET_MS = 60_000.0  # an offline pass over recorded frames has no real-time budget
SELFSUP_CROP_SIDE = 96  # crops are kept this small (the lite nets read 64): 10K proposals in < 300 MB


# track mates are the positives: 4 cm kept 99.8% of tracks to one instance on the demo's world (FEATURES.md)
SELFSUP_TRACK_RADIUS_M = 0.04


def unlabelled_training_crops(data_dir: Path, frame_stride: int = 1) -> dict[str, np.ndarray]:
    """Segment the training videos as the live segmenter does (no labels, no ground truth): crops, and
    track ids linking each video's proposals by world-frame centroid (`common.tracks`)."""
    import cv2

    from common.dataset import VideoReader, find_videos, frame_from_video
    from common.tracks import link_tracks, world_points
    from services.segmenter.core import Segmenter, SegmenterConfig

    seg = Segmenter(SegmenterConfig(time_budget_ms=OFFLINE_BUDGET_MS))  # offline: no frame may time out
    rgb, depth, videos, frames, cents, poses = [], [], [], [], [], []
    scale = 0.001
    for vdir in find_videos(Path(data_dir) / "train"):
        reader = VideoReader(vdir)
        for i in range(0, len(reader), frame_stride):
            frame, _ = frame_from_video(reader, i, vdir.name)
            ps = seg.process(frame)
            scale = ps.depth_scale
            for p in ps.proposals:
                side = SELFSUP_CROP_SIDE
                rgb.append(cv2.resize(p.rgb_crop, (side, side), interpolation=cv2.INTER_AREA))
                depth.append(cv2.resize(p.depth_crop, (side, side), interpolation=cv2.INTER_NEAREST))
                videos.append(vdir.name)
                frames.append(i)
                cents.append(p.centroid)
                poses.append(np.asarray(ps.pose, np.float64) if ps.pose is not None else np.eye(4))
    if not rgb:
        raise ValueError(f"selfsup: no proposals in the training videos under {data_dir}")
    world = world_points(np.asarray(cents, np.float64), np.asarray(poses))
    return {
        "rgb": np.stack(rgb),
        "depth": np.stack(depth),
        "depth_scale": np.float64(scale),
        "frames": np.asarray(frames),
        "tracks": link_tracks(videos, frames, world, SELFSUP_TRACK_RADIUS_M),
    }


def selfsup_stage(model: Any, cfg: Any, data_dir: Path) -> dict:
    """Self-supervised training of both streams on the user's unlabelled training proposals (track
    positives, `services.trainer.selfsup`); returns its figures."""
    import dataclasses as dc

    from services.trainer.selfsup import SelfSupConfig, train_selfsup

    t0 = time.perf_counter()
    d = unlabelled_training_crops(data_dir, cfg.selfsup_frame_stride)
    t_seg = time.perf_counter() - t0
    sc = dc.replace(SelfSupConfig(), iterations=cfg.pretrain_selfsup_iterations, seed=cfg.seed)
    res = train_selfsup(model, d["rgb"], d["depth"], float(d["depth_scale"]), d["tracks"], d["frames"], sc)
    return {
        "iterations": sc.iterations,
        "crops": res.crops,
        "tracks": res.tracks,
        "segment_seconds": round(t_seg, 1),
        "seconds": round(res.seconds, 1),
        "loss_first": float(np.mean(res.losses[:10])) if res.losses else None,
        "loss_last": float(np.mean(res.losses[-10:])) if res.losses else None,
    }


def pretrain_default_model(cfg: Any, work: Path, out_path: Path, data_dir: Path | None = None) -> dict:
    """Pretrain both streams and save the default model for the ten categories (fusion untrained).

    With `cfg.pretrain_selfsup_iterations` > 0 and `data_dir` (the demo's dataset), the generic pretraining
    is followed by self-supervised training on the unlabelled proposals of the training videos."""
    import torch

    from common.model.checkpoint import save_checkpoint
    from common.model.nets import build_model
    from services.trainer.pretrain import (
        PRETRAIN_PRESETS,
        RGBPretrainConfig,
        load_views,
        pretrain_depth,
        pretrain_rgb_synthetic,
    )

    if out_path.exists():
        return {"reused": str(out_path)}
    t0 = time.perf_counter()
    views_dir = render_generic_views(
        work / "views", cfg.pretrain_meshes_per_category, cfg.pretrain_points, cfg.seed
    )
    t_views = time.perf_counter() - t0
    vs = load_views(views_dir, 0.2, cfg.seed)
    dcfg = dataclasses.replace(
        PRETRAIN_PRESETS["cpu"], iterations=cfg.pretrain_depth_iterations, seed=cfg.seed
    )
    res = pretrain_depth(vs, cfg.arch, dcfg)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.arch, list(CATEGORIES))
    depth_state = {k: v for k, v in res.model.depth.state_dict().items() if not k.startswith("fc8")}
    missing, unexpected = model.depth.load_state_dict(depth_state, strict=False)
    rgb = pretrain_rgb_synthetic(
        model, RGBPretrainConfig(iterations=cfg.pretrain_rgb_iterations, seed=cfg.seed)
    )
    selfsup = None
    if getattr(cfg, "pretrain_selfsup_iterations", 0) > 0 and data_dir is not None:
        selfsup = selfsup_stage(model, cfg, data_dir)
    digest = hashlib.sha256(repr(sorted(dataclasses.asdict(dcfg).items())).encode()).hexdigest()[:8]
    meta = {
        "version": f"pretrained-{cfg.arch}-{digest}",
        "is_default": True,
        "kind": "pretrained-default",
        "rgb_init": "synthetic",
        "depth_init": "virtual views of generic CAD primitives",
        "depth_pretrain": res.metrics,
        "rgb_pretrain": rgb,
        "selfsup": selfsup,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(model, out_path, meta)
    return {
        "checkpoint": str(out_path),
        "views_seconds": round(t_views, 1),
        "seconds": round(time.perf_counter() - t0, 1),
        "depth_families": list(GENERIC_SHAPES),
        "depth_metrics": res.metrics,
        "rgb_metrics": rgb,
        "selfsup": selfsup,
        "depth_keys_not_loaded": list(missing) + list(unexpected),
    }


PRETRAIN_INFO = "pretrained.json"  # figures of a pretraining run in its own process, by the checkpoint


def pretrain_in_process(cfg_json: dict, work: Path, out_path: Path) -> None:
    """The target of the demo's pretraining process: one torch thread, figures to PRETRAIN_INFO."""
    import json

    import torch

    from weaksight.demo.config import DemoConfig

    torch.set_num_threads(1)
    info = pretrain_default_model(DemoConfig(**cfg_json), work, out_path)
    out_path.with_name(PRETRAIN_INFO).write_text(json.dumps(info, indent=1, default=str))
