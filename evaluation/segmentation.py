"""`weaksight eval segmentation DIR`: score segmenter proposals against ground-truth instance maps.

Every video folder under DIR (common.dataset.find_videos) that has instance/ ground truth is run through the
segmenter frame by frame; per video and overall it reports the paper's instance-wise P/R/F (IoU > 0.5) and
pixel-wise P/R/F, and the UOIS overlap / boundary P/R/F with %75, and the same per scene type (tabletop,
bin, shelf: the manifest's ``layout``) and per depth sensor model (tof, structured_light: ``sensor``;
recordings without them count as tabletop / tof). Where the videos have category/ ground truth it also
scores per ground-truth category (instance P/R/F, overlap P/R/F, %75, and how the unmatched objects were
lost: missed, split, merged; common.metrics.category_segmentation_counts), overall and per group. Writes ``segmentation_eval.json`` and
overlay PNGs of a few frames (ground truth contours in white, proposals filled in colour) into out_dir.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from common.categories import CATEGORIES
from common.dataset import VideoReader, find_videos, frame_of
from common.metrics import CategorySegmentationAccumulator, SegmentationAccumulator
from services.segmenter.core import Segmenter, SegmenterConfig, labels_from_proposals
from services.segmenter.overlay import proposals_overlay


def evaluate_segmentation(
    dataset_dir: str | Path,
    config: SegmenterConfig | None = None,
    out_dir: str | Path | None = None,
    max_frames: int | None = None,
    overlays_per_video: int = 2,
    show_progress: bool = True,
) -> dict:
    """Run the segmenter over every ground-truth video under dataset_dir; returns (and writes) the scores."""
    config = config or SegmenterConfig()
    videos = [v for v in find_videos(dataset_dir) if (v / "instance").is_dir()]
    if not videos:
        raise FileNotFoundError(f"{dataset_dir}: no video folder with instance/ ground truth found")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    seg = Segmenter(config)
    overall = SegmentationAccumulator()
    per_video: dict[str, dict] = {}
    groups: dict[str, SegmentationAccumulator] = {}
    cats = CategorySegmentationAccumulator(CATEGORIES)
    group_cats: dict[str, CategorySegmentationAccumulator] = {}
    times: list[float] = []
    statuses: dict[str, int] = {}
    with Progress(disable=not show_progress, transient=True) as progress:
        for vdir in videos:
            reader = VideoReader(vdir)
            vid = str(vdir.relative_to(dataset_dir)) if vdir != Path(dataset_dir) else vdir.name
            n = len(reader) if max_frames is None else min(len(reader), max_frames)
            acc = SegmentationAccumulator()
            vcats = CategorySegmentationAccumulator(CATEGORIES)
            task = progress.add_task(f"{config.method} {vid}", total=n)
            shots = (
                set(np.linspace(0, n - 1, overlays_per_video).round().astype(int).tolist()) if n else set()
            )
            for i in range(n):
                vf = reader[i]
                frame, gt = frame_of(reader, vf, vid), vf.instance
                if gt is None:
                    progress.advance(task)
                    continue
                pset = seg.process(frame)
                statuses[pset.status] = statuses.get(pset.status, 0) + 1
                times.append(pset.timings_ms.get("total", 0.0))
                pred = labels_from_proposals(pset)
                acc.add(gt, pred)
                if vf.category is not None:
                    vcats.add(gt, vf.category, pred)
                if out is not None and i in shots:
                    img = proposals_overlay(frame, pset, gt)
                    name = vid.replace("/", "_")
                    cv2.imwrite(str(out / f"overlay_{config.method}_{name}_{i:06d}.png"), img[..., ::-1])
                progress.advance(task)
            per_video[vid] = acc.summary()
            overall.merge(acc)
            cats.merge(vcats)
            extra = reader.manifest.extra
            for key in (f"layout={extra.get('layout', 'tabletop')}", f"sensor={extra.get('sensor', 'tof')}",
                        f"{extra.get('layout', 'tabletop')}+{extra.get('sensor', 'tof')}"):  # fmt: skip
                groups.setdefault(key, SegmentationAccumulator()).merge(acc)
                group_cats.setdefault(key, CategorySegmentationAccumulator(CATEGORIES)).merge(vcats)
    result = {
        "dataset": str(dataset_dir),
        "method": config.method,
        "config": config.model_dump(),
        "videos": per_video,
        "overall": overall.summary(),
        "groups": {k: g.summary() for k, g in sorted(groups.items())},
        "categories": cats.summary(),
        "group_categories": {k: g.summary() for k, g in sorted(group_cats.items())},
        "status_counts": statuses,
        "time_ms": {
            "median": float(np.median(times)) if times else 0.0,
            "p90": float(np.percentile(times, 90)) if times else 0.0,
        },
        "created": time.time(),
    }
    if out is not None:
        (out / f"segmentation_eval_{config.method}.json").write_text(json.dumps(result, indent=1))
    return result


def _row(name: str, s: dict) -> list[str]:
    i, p, u = s["instance"], s["pixel"], s["uois"]
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    return [
        name,
        str(s["frames"]),
        pct(i["precision"]),
        pct(i["recall"]),
        pct(i["f"]),
        pct(p["precision"]),
        pct(p["recall"]),
        pct(p["f"]),
        pct(u["overlap_f"]),
        pct(u["boundary_f"]),
        pct(u["confident_share"]),
    ]


HEADERS = [
    "video",
    "frames",
    "inst P",
    "inst R",
    "inst F",
    "pix P",
    "pix R",
    "pix F",
    "ovl F",
    "bnd F",
    "%75",
]


def results_table(results: list[dict], per_video: bool = True) -> Table:
    """One table for one or several methods' results (x100)."""
    table = Table(title="segmentation: instance (IoU>0.5), pixel, UOIS overlap/boundary F and %75 (x100)")
    table.add_column("method")
    for h in HEADERS:
        table.add_column(h, justify="right" if h != "video" else "left")
    for r in results:
        if per_video:
            for vid, s in r["videos"].items():
                table.add_row(r["method"], *_row(vid, s))
        for key, g in r.get("groups", {}).items():
            table.add_row(r["method"], *_row(key, g))
        table.add_row(f"[bold]{r['method']}[/bold]", *_row("[bold]overall[/bold]", r["overall"]))
    return table


CATEGORY_HEADERS = ["category", "objects", "inst P", "inst R", "inst F", "ovl P", "ovl R", "ovl F", "%75",
                    "missed", "split", "merged"]  # fmt: skip


def category_table(results: list[dict]) -> Table:
    """Per ground-truth category (x100; lost objects as counts): where a method loses which objects."""
    table = Table(title="segmentation per ground-truth category: instance, overlap, %75, lost objects (x100)")
    table.add_column("method")
    for h in CATEGORY_HEADERS:
        table.add_column(h, justify="left" if h == "category" else "right")
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    for r in results:
        for name, c in r.get("categories", {}).items():
            i, o, lost = c["instance"], c["overlap"], c["lost"]
            table.add_row(r["method"], name, str(int(c["objects"])), pct(i["precision"]), pct(i["recall"]),
                          pct(i["f"]), pct(o["precision"]), pct(o["recall"]), pct(o["f"]),
                          pct(c["confident_share"]), *(str(int(lost[k])) for k in ("missed", "split", "merged")))  # fmt: skip
    return table


def print_results(results: list[dict], per_video: bool = True, console: Console | None = None) -> None:
    if console is None:
        console = Console()
        if not console.is_terminal:
            console = Console(width=150)  # a log or a pipe: do not squeeze the columns
    console.print(results_table(results, per_video))
    if any(r.get("categories") for r in results):
        console.print(category_table(results))
