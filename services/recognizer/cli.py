"""`weaksight recognizer ...`: run the node, roll back its model, ask its status, write overlay pictures, bench."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from common.bus import BusError, ZenohBus
from common.cli import BusFlags, add_run_command, with_bus_flags
from services.recognizer.node import RecognizerNode

app = typer.Typer(
    name="recognizer", help="Recognizer: two-stream DCNN semantic results.", no_args_is_help=True
)
console = Console(stderr=True)
out = Console()


add_run_command(
    app,
    RecognizerNode,
    help="Run the recognizer: proposals in, semantic results out; serves features; hot-swaps models.",
)

InstanceArg = Annotated[str, typer.Option("--instance", help="recognizer instance ('*': every running one)")]
# these commands have always taken five of the six bus flags (no --zenoh-config)
bus_flags = with_bus_flags(only=("connect", "listen", "mode", "no_multicast", "prefix"))


def _bus(flags: BusFlags) -> ZenohBus:
    try:
        return ZenohBus(flags.plain_config())
    except (BusError, ValueError) as e:
        console.print(f"[red]recognizer: {e}[/red]")
        raise typer.Exit(2) from None


@app.command("rollback")
@bus_flags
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
    *,
    bus_flags: BusFlags,
) -> None:
    """Return running recognizers to their previous model version (switches between two batches)."""
    from services.recognizer.node import announce_rollback, request_rollback

    bus = _bus(bus_flags)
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
            name, was = (a.state.instance, a.state.model_version) if a.state else ("?", None)
            colour = "green" if a.ok else "red"
            out.print(f"[{colour}]{name}[/{colour}]: {a.detail} (was {was})")
            failed |= not a.ok
        if failed:
            raise typer.Exit(1)
    finally:
        bus.close()


@app.command("status")
@bus_flags
def status_cmd(
    instance: InstanceArg = "*",
    timeout: Annotated[float, typer.Option("--timeout")] = 3.0,
    *,
    bus_flags: BusFlags,
) -> None:
    """Which model each running recognizer uses (version, default or trained, previous version)."""
    from common.protocols.control import ControlClient

    bus = _bus(bus_flags)
    try:
        try:
            replies = ControlClient(bus, timeout).status(instance)
        except BusError:
            console.print("[yellow]no recognizer answered[/yellow]")
            raise typer.Exit(1) from None
        for a in replies:
            typer.echo(json.dumps(a.state.model_dump() if a.state else {}, default=str))
    finally:
        bus.close()


@app.command("overlay")
@bus_flags
def overlay_cmd(
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="folder for the PNGs")],
    camera: Annotated[str, typer.Option("--camera", help="camera id")] = "*",
    count: Annotated[int, typer.Option("--count", help="pictures to write")] = 10,
    timeout: Annotated[float, typer.Option("--timeout", help="seconds")] = 30.0,
    *,
    bus_flags: BusFlags,
) -> None:
    """Draw the running system's semantic stream on its colour frames (recorded videos: `weaksight eval overlay`)."""
    from services.recognizer import overlay

    bus = _bus(bus_flags)
    try:
        paths = overlay.overlay_stream(bus, camera, out_dir, count=count, timeout_s=timeout)
    finally:
        bus.close()
    out.print(f"wrote {len(paths)} pictures to {out_dir}")


def main() -> None:
    app()
