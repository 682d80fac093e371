"""`weaksight recognizer ...`: run the node, roll back its model, ask its status, write overlay pictures, bench."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from common.bus import BusConfig, BusError, ZenohBus
from common.cli import ConnectOpt, ListenOpt, ModeOpt, NoMcastOpt, add_run_command
from services.recognizer.node import RecognizerNode, RecognizerNodeConfig

app = typer.Typer(
    name="recognizer", help="Recognizer: two-stream DCNN semantic results.", no_args_is_help=True
)
console = Console(stderr=True)
out = Console()


def _make_node(cfg: RecognizerNodeConfig) -> RecognizerNode:
    node = RecognizerNode(ZenohBus(cfg.bus), cfg)
    node.owns_bus = True
    return node


add_run_command(
    app,
    "recognizer",
    RecognizerNodeConfig,
    _make_node,
    help="Run the recognizer: proposals in, semantic results out; serves features; hot-swaps models.",
)

InstanceArg = Annotated[str, typer.Option("--instance", help="recognizer instance ('*': every running one)")]
PrefixOpt = Annotated[str, typer.Option("--prefix", help="key prefix of the deployment")]


def _bus(connect, listen, mode, no_multicast, prefix: str) -> ZenohBus:
    try:
        cfg = BusConfig(
            mode=mode or "peer",
            connect=list(connect or []),
            listen=list(listen or []),
            multicast_scouting=not no_multicast,
            prefix=prefix,
        )
        return ZenohBus(cfg)
    except (BusError, ValueError) as e:
        console.print(f"[red]recognizer: {e}[/red]")
        raise typer.Exit(2) from None


@app.command("rollback")
def rollback_cmd(
    to: Annotated[str, typer.Option("--to", help="version to return to (default: the previous one)")] = "",
    instance: InstanceArg = "*",
    announce: Annotated[
        bool,
        typer.Option(
            "--announce", help="publish a ModelAnnouncement(action='rollback') instead of a request"
        ),
    ] = False,
    timeout: Annotated[float, typer.Option("--timeout", help="seconds to wait for replies")] = 5.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
) -> None:
    """Return running recognizers to their previous model version (switches between two batches)."""
    from services.recognizer.node import announce_rollback, request_rollback

    bus = _bus(connect, listen, mode, no_multicast, prefix)
    try:
        if announce:
            ann = announce_rollback(bus, to)
            out.print(f"published rollback announcement (version={ann.version or 'previous'})")
            return
        try:
            acks = request_rollback(bus, instance, to, timeout)
        except BusError as e:
            console.print(f"[red]rollback: {e}[/red]")
            raise typer.Exit(1) from None
        failed = False
        for a in acks:
            name = a.data.get("instance", "?")
            colour = "green" if a.ok else "red"
            out.print(f"[{colour}]{name}[/{colour}]: {a.detail} (was {a.data.get('model_version')})")
            failed |= not a.ok
        if failed:
            raise typer.Exit(1)
    finally:
        bus.close()


@app.command("status")
def status_cmd(
    instance: InstanceArg = "*",
    timeout: Annotated[float, typer.Option("--timeout")] = 3.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
) -> None:
    """Which model each running recognizer uses (version, default or trained, previous version)."""
    from common.messages import Ack

    bus = _bus(connect, listen, mode, no_multicast, prefix)
    try:
        acks = bus.request(f"{bus.keys.recognizer_control(instance)}?action=status", None, Ack, timeout)
        if not acks:
            console.print("[yellow]no recognizer answered[/yellow]")
            raise typer.Exit(1)
        for a in acks:
            typer.echo(json.dumps(a.data, default=str))
    finally:
        bus.close()


@app.command("overlay")
def overlay_cmd(
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="folder for the PNGs")],
    video: Annotated[
        Path | None, typer.Option("--video", help="a recorded video folder to recognize")
    ] = None,
    live: Annotated[
        bool, typer.Option("--live", help="draw the running system's semantic stream instead")
    ] = False,
    proposals: Annotated[
        str, typer.Option("--proposals", help="segmenter | gt (ground-truth instance masks)")
    ] = "segmenter",
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="weaksight checkpoint (default: untrained)")
    ] = None,
    arch: Annotated[str, typer.Option("--arch", help="paper | lite (for the default model)")] = "lite",
    device: Annotated[str, typer.Option("--device")] = "cpu",
    max_frames: Annotated[int | None, typer.Option("--max-frames")] = None,
    stride: Annotated[int, typer.Option("--stride", help="every N-th frame")] = 1,
    camera: Annotated[str, typer.Option("--camera", help="camera id (--live)")] = "*",
    count: Annotated[int, typer.Option("--count", help="pictures to write (--live)")] = 10,
    timeout: Annotated[float, typer.Option("--timeout", help="seconds (--live)")] = 30.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    no_multicast: NoMcastOpt = False,
    prefix: PrefixOpt = "weaksight",
) -> None:
    """Write colour frames with the semantic map and class names drawn on."""
    from services.recognizer import overlay

    if (video is None) == (not live):
        raise typer.BadParameter("give exactly one of --video DIR or --live")
    if live:
        bus = _bus(connect, listen, mode, no_multicast, prefix)
        try:
            paths = overlay.overlay_stream(bus, camera, out_dir, count=count, timeout_s=timeout)
        finally:
            bus.close()
    else:
        from rich.progress import Progress

        from services.recognizer.core import Recognizer, RecognizerConfig

        if proposals not in ("segmenter", "gt"):
            raise typer.BadParameter(f"{proposals!r}: expected segmenter or gt", param_hint="--proposals")
        try:
            rec = Recognizer(RecognizerConfig(arch=arch, device=device, checkpoint=str(checkpoint or "")))
        except ValueError as e:
            console.print(f"[red]overlay: {e}[/red]")
            raise typer.Exit(2) from None
        with Progress(console=console) as prog:
            task = prog.add_task("overlay", total=None)
            paths = overlay.overlay_video(
                video,
                out_dir,
                rec,
                proposals,
                max_frames,
                stride,
                progress=lambda: prog.advance(task),  # type: ignore[arg-type]
            )
    out.print(f"wrote {len(paths)} pictures to {out_dir}")


@app.command("bench")
def bench_cmd(
    archs: Annotated[str, typer.Option("--archs", help="comma list: lite,paper")] = "lite,paper",
    batches: Annotated[str, typer.Option("--batches")] = "1,8,32",
    lite_iters: Annotated[int, typer.Option("--lite-iters")] = 20,
    paper_iters: Annotated[int, typer.Option("--paper-iters")] = 1,
    threads: Annotated[int, typer.Option("--threads", help="torch threads (0: torch default)")] = 1,
    device: Annotated[str, typer.Option("--device")] = "cpu",
    accuracy: Annotated[
        bool, typer.Option("--accuracy", help="also train lite nets to measure input size vs accuracy")
    ] = False,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the report here")] = None,
) -> None:
    """Proposals/s, frame latency and peak memory of the paper and lite nets (same as `weaksight bench recognizer`)."""
    from services.recognizer.bench import run_recognizer_bench

    res = run_recognizer_bench(
        archs=tuple(a for a in archs.split(",") if a),
        batch_sizes=tuple(int(b) for b in batches.split(",") if b),
        lite_iters=lite_iters,
        paper_iters=paper_iters,
        threads=threads,
        device=device,
        accuracy=accuracy,
    )
    try:
        from weaksight.benchutil import print_table, write_report

        print_table("recognizer throughput", res["rows"])
        print_table("recognizer frame latency", res["frame"])
        print_table("memory", [{"arch": k, **v} for k, v in res["memory"].items() if isinstance(v, dict)])
        if "accuracy" in res:
            print_table("lite input size vs accuracy", res["accuracy"]["rows"])
        write_report(json_path, "recognizer", res, res["settings"])
    except ImportError:
        out.print(json.dumps(res, indent=1, default=str))
        if json_path:
            json_path.write_text(json.dumps(res, indent=1, default=str))


def main() -> None:
    app()
