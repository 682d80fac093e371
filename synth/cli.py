"""`weaksight synth`: generate synthetic videos, virtual depth views of CAD models, and previews."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from common.categories import CATEGORIES

app = typer.Typer(
    help="Synthetic industrial RGB-D world: videos with ground truth, CAD virtual depth views.",
    no_args_is_help=True,
)

MESH_SUFFIXES = (".off", ".ply", ".obj", ".stl")


@app.command()
def scenes(
    out: Path = typer.Option(
        ..., "--out", help="dataset folder to write (train/<category>_k/, test/mixed_k/)"
    ),
    videos: int = typer.Option(1, "--videos", help="training videos per category (one category each)"),
    test_videos: int = typer.Option(2, "--test-videos", help="mixed test videos with unseen instances"),
    seed: int = typer.Option(0, "--seed", help="world seed (instances, split, scenes, noise)"),
    frames: int = typer.Option(20, "--frames", help="frames per video (5 fps)"),
    objects: int = typer.Option(6, "--objects", help="objects per video"),
    width: int = typer.Option(960, "--width"),
    height: int = typer.Option(540, "--height"),
    layouts: str = typer.Option(
        "tabletop", "--layouts", help="comma-separated scene layouts mixed over the videos: tabletop,bin,shelf"
    ),
    sensors: str = typer.Option(
        "tof", "--sensors", help="comma-separated depth sensors mixed over the videos: tof,structured_light"
    ),
    valid_share: float = typer.Option(
        0.27, "--valid-share", help="structured light: share of the pixels with depth (0.2-0.6)"
    ),
) -> None:
    """Render a dataset of videos (colour, depth, instance/category ground truth, poses): table tops, bins
    and shelves, seen by a time-of-flight or a structured-light depth sensor."""
    from synth.video import generate_dataset

    try:
        mix = {
            "layouts": [x.strip() for x in layouts.split(",") if x.strip()],
            "sensors": [x.strip().replace("-", "_") for x in sensors.split(",") if x.strip()],
        }
        if not 0 < valid_share <= 1:
            raise ValueError(f"valid_share: must be in (0, 1], got {valid_share}")
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None

    summary = generate_dataset(
        out,
        train_videos_per_category=videos,
        test_videos=test_videos,
        frames_per_video=frames,
        objects_per_video=objects,
        seed=seed,
        width=width,
        height=height,
        valid_share=valid_share,
        **mix,
    )
    typer.echo(
        f"wrote {summary['num_videos']} videos, {summary['num_frames']} frames to {out} in {summary['seconds']} s"
    )


@app.command()
def meshes(
    out: Path = typer.Option(..., "--out", help="folder to write <category>/<instance>.ply into"),
    seed: int = typer.Option(0, "--seed", help="world seed"),
    split: str = typer.Option("all", "--split", help="train, test or all"),
    per_category: int = typer.Option(0, "--per-category", help="at most this many per category (0 = all)"),
) -> None:
    """Export the procedural meshes as .ply, one subfolder per category (input for `synth views`)."""
    import open3d as o3d

    from synth.meshes import to_open3d
    from synth.objects import World

    world = World(seed=seed)
    count = 0
    for cat in CATEGORIES:
        specs = world.instances(cat, split)
        specs = specs[:per_category] if per_category > 0 else specs
        (out / cat).mkdir(parents=True, exist_ok=True)
        for spec in specs:
            o3d.io.write_triangle_mesh(str(out / cat / f"{spec.id}.ply"), to_open3d(world.mesh(spec)))
            count += 1
    typer.echo(f"wrote {count} meshes under {out}")


def _views_job(job: tuple[str, str, int, float, int]) -> str:
    """One model -> its .npz (a top-level function so a process pool can run it)."""
    import numpy as np

    from synth.views import virtual_depth_views

    src, dst, num_points, noise_std, seed = job
    try:
        depth = virtual_depth_views(src, num_points=num_points, noise_std=noise_std, seed=seed)
    except (ValueError, OSError, RuntimeError) as e:  # one unreadable mesh must not stop the folder
        return f"skip:{src}: {e}"
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(dst, depth=depth)
    return dst


@app.command()
def views(
    meshes: Path = typer.Option(
        ..., "--meshes", help="folder whose subfolders are classes (.off/.ply/.obj/.stl)"
    ),
    out: Path = typer.Option(
        ..., "--out", help="folder for <class>/<model>.npz (depth: 30x224x224 float32 m)"
    ),
    num_points: int = typer.Option(
        40000, "--num-points", help="surface samples per model (the paper: 40,000)"
    ),
    noise_std: float = typer.Option(0.002, "--noise-std", help="white noise on the points, metres"),
    seed: int = typer.Option(0, "--seed"),
    workers: int = typer.Option(1, "--workers", help="processes (one model each at a time)"),
    preview: bool = typer.Option(True, "--preview/--no-preview", help="also write one PNG strip per class"),
) -> None:
    """The paper's Depth-Net pretraining data: 30 virtual depth maps per CAD model (e.g. ModelNet40)."""
    from concurrent.futures import ProcessPoolExecutor

    import numpy as np
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    if not meshes.is_dir():
        raise typer.BadParameter(f"--meshes: {meshes} is not a folder")
    if workers < 1:
        raise typer.BadParameter(f"--workers: must be >= 1, got {workers}")
    files = sorted(p for p in meshes.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if not files:
        raise typer.BadParameter(f"--meshes: no {'/'.join(MESH_SUFFIXES)} files under {meshes}")
    jobs, where = [], {}  # where: source file -> (class, .npz path relative to out)
    for i, f in enumerate(files):
        rel = f.relative_to(meshes)
        cls = rel.parts[0] if len(rel.parts) > 1 else "unlabelled"
        dst = out / cls / (f.stem + ".npz")
        where[str(f)] = (cls, str(dst.relative_to(out)))
        jobs.append((str(f), str(dst), num_points, noise_std, seed + i))
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
    )
    skipped: list[str] = []  # "file: why" of every mesh that could not be read
    with Progress(*columns) as prog:
        task = prog.add_task("virtual views", total=len(jobs))
        pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None
        try:
            for res in pool.map(_views_job, jobs) if pool else map(_views_job, jobs):
                if res.startswith("skip:"):
                    skipped.append(res[len("skip:") :])
                prog.advance(task)
        finally:
            if pool is not None:
                pool.shutdown()
    bad = {line.split(": ", 1)[0] for line in skipped}
    index: dict[str, list[str]] = {}
    for src, (cls, rel) in where.items():
        if src not in bad:
            index.setdefault(cls, []).append(rel)
    if not index:
        raise typer.BadParameter(
            f"--meshes: none of the {len(files)} meshes under {meshes} could be read, e.g. {skipped[0]}"
        )
    out.mkdir(parents=True, exist_ok=True)
    meta = {"classes": sorted(index), "files": index, "shape": [30, 224, 224], "unit": "m"}
    if skipped:  # kept in index.json too, so the unreadable files can be fixed or removed
        meta["skipped"] = skipped
    (out / "index.json").write_text(json.dumps(meta, indent=1))
    if preview:
        import cv2

        from synth.preview import colorize_depth

        for cls, rels in index.items():
            depth = np.load(out / rels[0])["depth"]
            strip = np.concatenate([colorize_depth(d) for d in depth[::3]], 1)
            cv2.imwrite(str(out / f"{cls}_views.png"), strip[..., ::-1])
    n_ok = sum(len(r) for r in index.values())
    typer.echo(f"wrote {n_ok} models x 30 views for {len(index)} classes to {out}")
    if skipped:
        typer.echo(f"skipped {len(skipped)} unreadable meshes:", err=True)
        for line in skipped:
            typer.echo(f"  {line}", err=True)


@app.command()
def preview(
    video_dir: Path | None = typer.Argument(
        None, help="a video folder (written by `synth scenes` or the bridge)"
    ),
    out: Path = typer.Option(
        Path("synth_preview.png"), "--out", help="contact sheet PNG (colour, depth, instance, category)"
    ),
    rows: int = typer.Option(4, "--rows", help="frames on the sheet"),
    objects: Path | None = typer.Option(
        None, "--objects", help="also write a sheet of objects per category here"
    ),
    seed: int = typer.Option(0, "--seed", help="world seed for the objects sheet"),
    per_category: int = typer.Option(6, "--per-category", help="objects per category on the objects sheet"),
) -> None:
    """Write a contact sheet of a video and/or a sheet of objects per category."""
    from synth.objects import World
    from synth.preview import category_sheet, video_contact_sheet

    if video_dir is None and objects is None:
        raise typer.BadParameter("give a VIDEO_DIR, --objects PNG, or both")
    if video_dir is not None:
        typer.echo(f"wrote {video_contact_sheet(video_dir, out, rows=rows)}")
    if objects is not None:
        typer.echo(f"wrote {category_sheet(objects, world=World(seed), per_category=per_category)}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
