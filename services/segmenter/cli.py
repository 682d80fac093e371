"""`weaksight segmenter ...`: run the service, or segment one frame of a video folder into an overlay PNG.
Scoring against ground truth is `weaksight eval segmentation`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import cv2
import typer

from common.cli import add_run_command, console
from services.segmenter.core import Segmenter, SegmenterConfig
from services.segmenter.node import SegmenterNode

app = typer.Typer(
    help="Segmenter: 3D objectness proposals from RGB-D frames.", no_args_is_help=True, add_completion=False
)

add_run_command(app, SegmenterNode, help="Run the segmenter service: Frames in, ProposalSets out.")

MethodOpt = Annotated[str, typer.Option("--method", "-m", help="refined (default) | paper | dbscan")]


@app.command("once")
def once(
    video_dir: Annotated[Path, typer.Argument(help="a video folder (weaksight-video/1 layout)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="overlay PNG to write")] = Path("segment.png"),
    frame_index: Annotated[int, typer.Option("--frame", "-f", help="frame index")] = 0,
    method: MethodOpt = "refined",
) -> None:
    """Segment one frame and write an overlay image (proposals in colour, ground truth contours in white)."""
    from common.dataset import VideoReader, frame_from_video
    from services.segmenter.overlay import proposals_overlay

    try:
        reader = VideoReader(video_dir)
    except (FileNotFoundError, OSError) as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2) from None
    if not 0 <= frame_index < len(reader):
        console.print(f"[red]--frame: {frame_index} is outside 0..{len(reader) - 1}[/red]")
        raise typer.Exit(2)
    frame, gt = frame_from_video(reader, frame_index, video_dir.name)
    seg = Segmenter(SegmenterConfig(method=method))
    pset = seg.process(frame)
    img = proposals_overlay(frame, pset, gt)
    if not cv2.imwrite(str(out), img[..., ::-1]):
        console.print(f"[red]--out: could not write {out}[/red]")
        raise typer.Exit(2)
    summary = {
        "status": pset.status,
        "error": pset.error,
        "proposals": len(pset.proposals),
        "timings_ms": pset.timings_ms,
        "overlay": str(out),
    }
    typer.echo(json.dumps(summary))


def main() -> None:
    app()
