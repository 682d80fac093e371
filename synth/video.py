"""Synthetic RGB-D videos of table-tops in the bridge's folder format (`common.dataset`), with ground truth."""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from common.categories import CATEGORIES, category_id
from common.dataset import Intrinsics, Manifest, VideoFrame, VideoWriter
from synth.camera import ArcConfig, arc_poses, kinect_intrinsics
from synth.layouts import LAYOUTS, LayoutConfig, build_layout_scene, camera_arc
from synth.objects import World, WorldConfig
from synth.render import SceneRenderer, SensorConfig
from synth.scene import Scene, build_scene
from synth.structured_light import SENSORS, StructuredLightConfig

VIDEO_FPS = 5.0  # the paper's Kinect v2 videos: 5-6 fps
SOURCE = "weaksight.synth"


def _check_args(
    split: str, categories, num_objects: int, num_frames: int, width: int, height: int
) -> list[str]:
    if split not in ("train", "test"):
        raise ValueError(f"split: must be 'train' or 'test', got {split!r}")
    if num_objects < 1:
        raise ValueError(f"num_objects: must be >= 1, got {num_objects}")
    if num_frames < 1:
        raise ValueError(f"num_frames: must be >= 1, got {num_frames}")
    if width < 8 or height < 8:
        raise ValueError(f"width/height: too small ({width}x{height})")
    cats = list(CATEGORIES) if categories is None else list(categories)
    if not cats:
        raise ValueError("categories: empty list")
    for c in cats:
        category_id(c)  # raises a clear ValueError for an unknown name
    return cats


def choose_instances(
    world: World, split: str, categories: list[str], num_objects: int, rng: np.random.Generator
):
    """One category: that category's instances; several: spread over them. Without repeats while possible."""
    pool = [s for c in categories for s in world.instances(c, split)]
    if len(categories) > 1:
        # round-robin over a shuffled category order so a mixed scene really is mixed
        order = [categories[i] for i in rng.permutation(len(categories))]
        picks = []
        per_cat = {
            c: [world.instances(c, split)[i] for i in rng.permutation(len(world.instances(c, split)))]
            for c in order
        }
        k = 0
        while len(picks) < num_objects:
            c = order[k % len(order)]
            lst = per_cat[c]
            picks.append(lst[(k // len(order)) % len(lst)])
            k += 1
        return picks
    idx = rng.permutation(len(pool))
    return [pool[idx[i % len(pool)]] for i in range(num_objects)]


def make_scene(
    *, split: str, categories: list[str], num_objects: int, seed: int, world: World, layout: str = "tabletop"
) -> tuple[Scene, np.random.Generator]:
    rng = np.random.default_rng([int(seed), 1234])
    specs = choose_instances(world, split, categories, num_objects, rng)
    if layout == "tabletop":
        return build_scene(specs, rng), rng
    cfg = LayoutConfig.shelf() if layout == "shelf" else LayoutConfig()
    return build_layout_scene(specs, rng, cfg), rng


def make_sensor(sensor: str, valid_share: float = 0.27) -> SensorConfig | StructuredLightConfig:
    """The depth sensor model by name: "tof" (Kinect v2, dense) or "structured_light" (a sparse dot pattern)."""
    if sensor == "tof":
        return SensorConfig()
    if sensor == "structured_light":
        return StructuredLightConfig(valid_share=float(valid_share))
    raise ValueError(f"sensor: expected one of {', '.join(SENSORS)}, got {sensor!r}")


def iter_video_frames(
    *,
    split: str = "train",
    categories: list[str] | None = None,
    num_objects: int = 6,
    num_frames: int = 20,
    seed: int = 0,
    width: int = 960,
    height: int = 540,
    world: World | None = None,
    noise: bool = True,
    layout: str = "tabletop",
    sensor: str = "tof",
    valid_share: float = 0.27,
) -> tuple[Intrinsics, Manifest, Iterator[VideoFrame]]:
    """The frames of one synthetic video without touching disk (the bridge's synthetic source).

    `layout` is "tabletop", "bin" or "shelf" (synth/layouts.py); `sensor` "tof" or "structured_light" (with
    `valid_share` of the pixels holding depth). The scene is built eagerly (so the manifest is complete);
    frames are rendered lazily."""
    cats = _check_args(split, categories, num_objects, num_frames, width, height)
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    sensor_cfg = make_sensor(sensor, valid_share)
    world = world if world is not None else World(seed=0)
    scene, rng = make_scene(
        split=split, categories=cats, num_objects=num_objects, seed=seed, world=world, layout=layout
    )
    K = kinect_intrinsics(width, height)
    if layout == "tabletop":
        poses = arc_poses(num_frames, scene.centre, rng, ArcConfig())
    else:  # look into the bin or compartment, at its middle a little above the floor
        poses = arc_poses(num_frames, np.array([0.0, 0.0, 0.05]), rng, camera_arc(layout))
    renderer = SceneRenderer(scene, K, light_seed=int(seed), sensor=sensor_cfg)
    manifest = Manifest(
        camera_id=f"synth-{split}-{seed}",
        fps=VIDEO_FPS,
        num_frames=num_frames,
        depth_scale=0.001,
        categories=list(CATEGORIES),
        instances=[
            {
                "id": o.instance_id,
                "category": o.spec.category,
                "category_id": o.category_id,
                "instance": o.spec.id,
                "pose": np.round(o.pose(), 6).tolist(),
                "touching": sorted(o.touching),
                "color_names": o.spec.params["material"]["color_names"],
            }
            for o in scene.objects
        ],
        split=split,
        source=SOURCE,
        extra={
            "seed": int(seed),
            "world_seed": world.seed,
            "video_categories": cats,
            "noise": bool(noise),
            "scene_centre": np.round(scene.centre, 6).tolist(),
            "camera_model": "Kinect v2 colour (1920x1080, f=1081.37) scaled; depth registered to colour",
            "sensor_model": asdict(renderer.sensor) if noise else None,
            "layout": layout,
            "sensor": sensor,
            "walls": list(scene.walls),
        },
    )

    def frames() -> Iterator[VideoFrame]:
        for i, pose in enumerate(poses):
            r = renderer.render(pose, np.random.default_rng([int(seed), i, 4321]), noise=noise)
            yield VideoFrame(
                index=i,
                color=r.color,
                depth=r.depth_mm(),
                pose=pose,
                instance=r.instance,
                category=r.category,
            )

    return K, manifest, frames()


def generate_video(
    out_dir: str | Path,
    *,
    split: str = "train",
    categories: list[str] | None = None,
    num_objects: int = 6,
    num_frames: int = 20,
    seed: int = 0,
    width: int = 960,
    height: int = 540,
    world: World | None = None,
    noise: bool = True,
    progress=None,
    layout: str = "tabletop",
    sensor: str = "tof",
    valid_share: float = 0.27,
) -> Path:
    """Render one video folder (colour, depth, instance and category PNGs, poses, manifest) to out_dir."""
    K, manifest, frames = iter_video_frames(
        layout=layout,
        sensor=sensor,
        valid_share=valid_share,
        split=split,
        categories=categories,
        num_objects=num_objects,
        num_frames=num_frames,
        seed=seed,
        width=width,
        height=height,
        world=world,
        noise=noise,
    )
    out = Path(out_dir)
    # PNG encoding (in OpenCV, without the GIL) of frame i overlaps the rendering of frame i + 1.
    with VideoWriter(out, K, manifest) as w, ThreadPoolExecutor(max_workers=1) as pool:
        pending = None
        for f in frames:
            if pending is not None:
                pending.result()
                if progress is not None:
                    progress()
            pending = pool.submit(w.write, f)
        if pending is not None:
            pending.result()
            if progress is not None:
                progress()
    return out


def generate_dataset(
    out_dir: str | Path,
    *,
    train_videos_per_category: int = 1,
    test_videos: int = 2,
    frames_per_video: int = 20,
    objects_per_video: int = 6,
    seed: int = 0,
    width: int = 960,
    height: int = 540,
    show_progress: bool = True,
    test_frames_per_video: int | None = None,
    test_objects_per_video: int | None = None,
    workers: int = 1,
    layouts: tuple[str, ...] | list[str] = ("tabletop",),
    sensors: tuple[str, ...] | list[str] = ("tof",),
    valid_share: float = 0.27,
    instances_per_category: int | None = None,
) -> dict:
    """Train videos of one category each (the paper's controlled capture) and mixed test videos of unseen
    instances, under out_dir/train/<category>_<k>/ and out_dir/test/mixed_<k>/. Test videos may have their
    own length and object count (default: the training videos').

    `workers` > 1 renders that many videos at once in separate processes (each video is a pure function of
    its seed and the world, so the output is the same as with one worker).

    `layouts` and `sensors` mix scene layouts and depth sensors over the videos: video k (train and test
    numbered separately) gets layout k mod L and sensor (k div L) mod S, so every pair occurs.

    `instances_per_category`: the world's catalogue size (None: `WorldConfig`'s, the paper's 22); more
    instances with more, shorter videos show the nets more objects for the same number of frames."""
    if train_videos_per_category < 0 or test_videos < 0:
        raise ValueError(
            f"train_videos_per_category/test_videos: must be >= 0, got {train_videos_per_category}/{test_videos}"
        )
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    layouts, sensors = list(layouts), list(sensors)
    for name, got, allowed in (("layouts", layouts, LAYOUTS), ("sensors", sensors, SENSORS)):
        bad = [x for x in got if x not in allowed] or ([] if got else ["(empty)"])
        if bad:
            raise ValueError(f"{name}: {bad[0]!r} is not one of {', '.join(allowed)}")
    out = Path(out_dir)
    n_inst = instances_per_category
    world_config = WorldConfig() if n_inst is None else WorldConfig(instances_per_category=int(n_inst))
    world = World(seed=seed, config=world_config)

    def mix(k: int) -> dict:
        return {"layout": layouts[k % len(layouts)], "sensor": sensors[(k // len(layouts)) % len(sensors)],
                "valid_share": valid_share}  # fmt: skip

    jobs = []
    for ci, cat in enumerate(CATEGORIES):
        for k in range(train_videos_per_category):
            jobs.append(("train", [cat], out / "train" / f"{cat}_{k:02d}", seed * 100003 + ci * 1009 + k, mix(k)))
    for k in range(test_videos):
        jobs.append(("test", None, out / "test" / f"mixed_{k:02d}", seed * 100003 + 50000 + k, mix(k)))
    t_frames = frames_per_video if test_frames_per_video is None else int(test_frames_per_video)
    t_objects = objects_per_video if test_objects_per_video is None else int(test_objects_per_video)
    size = {"train": (frames_per_video, objects_per_video), "test": (t_frames, t_objects)}
    t0 = time.perf_counter()
    videos = [
        {
            "path": str(path.relative_to(out)),
            "split": split,
            "categories": cats or list(CATEGORIES),
            "seed": vseed,
            "layout": m["layout"],
            "sensor": m["sensor"],
        }
        for split, cats, path, vseed, m in jobs
    ]
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        disable=not show_progress,
    ) as prog:
        task = prog.add_task("synth frames", total=sum(size[j[0]][0] for j in jobs))

        def kw(split: str) -> dict:
            frames, objects = size[split]
            return dict(num_objects=objects, num_frames=frames, width=width, height=height)

        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=workers) as pool:
                futs = {
                    pool.submit(_render_job, path, split, cats, vseed, seed, world_config, {**kw(split), **m}): split
                    for split, cats, path, vseed, m in jobs
                }
                for f in as_completed(futs):
                    f.result()
                    prog.advance(task, size[futs[f]][0])
        else:
            for split, cats, path, vseed, m in jobs:
                prog.update(task, description=f"{split} {path.name}")
                generate_video(
                    path,
                    split=split,
                    categories=cats,
                    seed=vseed,
                    world=world,
                    progress=lambda: prog.advance(task),
                    **kw(split),
                    **m,
                )
    summary = {
        "out_dir": str(out),
        "world_seed": seed,
        "videos": videos,
        "num_videos": len(videos),
        "num_frames": sum(size[j[0]][0] for j in jobs),
        "train_instances": {c: len(world.instances(c, "train")) for c in CATEGORIES},
        "test_instances": {c: len(world.instances(c, "test")) for c in CATEGORIES},
        "instances_per_category": world_config.instances_per_category,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    import json

    (out / "dataset.json").write_text(json.dumps(summary, indent=1))
    return summary


def _render_job(
    path: Path, split: str, cats, vseed: int, world_seed: int, world_config: WorldConfig, kw: dict
) -> Path:
    """One video of `generate_dataset` in a worker process (the world is rebuilt there from its seed)."""
    world = World(seed=world_seed, config=world_config)
    return generate_video(path, split=split, categories=cats, seed=vseed, world=world, **kw)
