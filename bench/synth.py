"""`weaksight bench synth`: render time of one 540x960 frame with ground truth and noise, and the time to write
a 100-frame video folder."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from common.categories import CATEGORIES

RENDER_TARGET_MS = 150.0  # the target for one 540x960 frame with ground truth and noise


def _stats(xs: list[float]) -> dict:
    a = np.asarray(xs, dtype=float)
    return {
        "mean": round(float(a.mean()), 2),
        "median": round(float(np.median(a)), 2),
        "p90": round(float(np.percentile(a, 90)), 2),
        "min": round(float(a.min()), 2),
    }


def run_synth_bench(
    *,
    width: int = 960,
    height: int = 540,
    render_frames: int = 20,
    video_frames: int = 100,
    num_objects: int = 6,
    seed: int = 0,
    out_dir: str | Path | None = None,
    quick: bool = False,
) -> dict:
    """Figures (milliseconds / seconds) for the synthetic world; `out_dir` keeps the 100-frame video.

    quick: a smoke test (3 frames rendered, a 5-frame video), not the target figures."""
    if quick:
        render_frames, video_frames = min(render_frames, 3), min(video_frames, 5)
    from synth.camera import arc_poses, kinect_intrinsics
    from synth.objects import World
    from synth.render import SceneRenderer
    from synth.video import generate_video, make_scene

    if render_frames < 1 or video_frames < 1:
        raise ValueError(f"render_frames/video_frames: must be >= 1, got {render_frames}/{video_frames}")
    world = World(seed=seed)
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    scene, rng = make_scene(
        split="test", categories=list(CATEGORIES), num_objects=num_objects, seed=seed, world=world
    )
    K = kinect_intrinsics(width, height)
    renderer = SceneRenderer(scene, K, light_seed=seed)
    setup_ms = 1000 * (time.perf_counter() - t0)
    poses = arc_poses(render_frames + 1, scene.centre, rng)
    renderer.render(poses[0], np.random.default_rng(0))  # warm-up (allocations, open3d BVH build)
    wall, cpu, parts = [], [], {"cast": [], "shade": [], "sensor": []}
    for i, pose in enumerate(poses[1:]):
        c0, w0 = time.process_time(), time.perf_counter()
        renderer.render(pose, np.random.default_rng(i))
        wall.append(1000 * (time.perf_counter() - w0))
        cpu.append(1000 * (time.process_time() - c0))
        for k in parts:
            parts[k].append(renderer.last_timing_ms[k])
    tmp = None
    if out_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="synth_bench_")
        out_dir = tmp.name
    vdir = Path(out_dir) / "bench_video"
    w0 = time.perf_counter()
    generate_video(
        vdir,
        split="test",
        num_objects=num_objects,
        num_frames=video_frames,
        seed=seed,
        width=width,
        height=height,
        world=world,
    )
    video_s = time.perf_counter() - w0
    size_mb = sum(p.stat().st_size for p in vdir.rglob("*") if p.is_file()) / 1e6
    if tmp is not None:
        tmp.cleanup()
    median = float(np.median(wall))
    return {
        "settings": {
            "quick": quick,
            "width": width,
            "height": height,
            "render_frames": render_frames,
            "video_frames": video_frames,
            "num_objects": num_objects,
            "seed": seed,
        },
        "scene_setup_ms": round(setup_ms, 1),
        "render_ms": _stats(wall),
        "render_cpu_ms": _stats(cpu),
        "render_parts_wall_median_ms": {k: round(float(np.median(v)), 2) for k, v in parts.items()},
        "render_target_ms": RENDER_TARGET_MS,
        "render_meets_target": median < RENDER_TARGET_MS,
        # CPU time excludes waiting for a core, the better figure on a shared machine (the renderer is
        # single-threaded but for open3d's ray casts of the objects' pixels)
        "render_cpu_meets_target": float(np.median(cpu)) < RENDER_TARGET_MS,
        "video_write_s": round(video_s, 2),
        "video_ms_per_frame": round(1000 * video_s / video_frames, 1),
        "video_size_mb": round(size_mb, 1),
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpu_count": os.cpu_count(),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run_synth_bench(), indent=1))
