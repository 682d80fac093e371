"""`weaksight bridge ...`: run the sensor bridge, or look at a source without publishing it."""

from __future__ import annotations

import itertools
import sys
from typing import Annotated

import typer

from common.cli import (
    ConfigOpt,
    ConnectOpt,
    InstanceOpt,
    ListenOpt,
    ModeOpt,
    NoMcastOpt,
    PrintOpt,
    SetOpt,
    build_config,
    console,
    run_node,
    setup_logging,
)
from common.config import effective_config_toml

app = typer.Typer(help="Sensor bridge: publish RGB-D frames.", no_args_is_help=True, add_completion=False)

SOURCE_HELP = (
    "folder:PATH (video or dataset folder) | tum:PATH | shared:NAME[#opaque|#all] | uois:PATH | "
    "cleargrasp:PATH | synthetic[:frames=20,seed=0,split=train,objects=6,width=960,height=540] | "
    "realsense[:SERIAL] | rsbag:FILE.bag | a bare PATH (layout sniffed)"
)


@app.command("run")
def run(
    source: Annotated[str | None, typer.Option("--source", "-S", help=SOURCE_HELP)] = None,
    camera_id: Annotated[str | None, typer.Option("--camera-id", help="camera id in the key")] = None,
    rate: Annotated[float | None, typer.Option("--rate", help="frames/s (0 = as fast as possible)")] = None,
    delivery: Annotated[
        str | None, typer.Option("--delivery", help="latest (drop old, counted) or reliable")
    ] = None,
    loop: Annotated[bool | None, typer.Option("--loop/--no-loop", help="start again at the end")] = None,
    start: Annotated[int | None, typer.Option("--start", help="first frame index")] = None,
    stop: Annotated[int | None, typer.Option("--stop", help="one past the last frame index")] = None,
    stride: Annotated[int | None, typer.Option("--stride", help="publish every N-th frame")] = None,
    resize: Annotated[float | None, typer.Option("--resize", help="spatial factor, e.g. 0.5")] = None,
    max_frames: Annotated[int | None, typer.Option("--max-frames", help="stop after N frames")] = None,
    color_codec: Annotated[str | None, typer.Option("--color-codec", help="raw | png | jpeg")] = None,
    depth_codec: Annotated[str | None, typer.Option("--depth-codec", help="raw | png (lossless)")] = None,
    wait_subscriber: Annotated[
        float | None, typer.Option("--wait-subscriber", help="wait up to S seconds for a subscriber")
    ] = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: ModeOpt = None,
    no_multicast: NoMcastOpt = False,
    instance: InstanceOpt = None,
    print_config: PrintOpt = False,
) -> None:
    """Publish Frames from a source on <prefix>/cam/<camera-id>/frame."""
    from services.bridge.node import BridgeConfig, BridgeNode

    extra = dict(
        source=source,
        camera_id=camera_id,
        rate_hz=rate,
        delivery=delivery,
        loop=loop,
        start=start,
        stop=stop,
        stride=stride,
        resize=resize,
        max_frames=max_frames,
        wait_for_subscriber_s=wait_subscriber,
    )
    codecs = [f"bus.color_codec={color_codec}"] * bool(color_codec) + [
        f"bus.depth_codec={depth_codec}"
    ] * bool(depth_codec)
    sets = [*(set_ or []), *codecs]
    cfg = build_config(
        BridgeConfig, "bridge", config, sets, connect, listen, mode, no_multicast, instance, extra
    )
    if print_config:
        sys.stdout.write(effective_config_toml(cfg, "bridge"))
        return
    setup_logging(cfg.log_level)
    run_node(BridgeNode.from_config, cfg)


@app.command("probe")
def probe(
    source: Annotated[str, typer.Argument(help=SOURCE_HELP)],
    frames: Annotated[int, typer.Option("--frames", help="read this many frames")] = 3,
    resize: Annotated[float, typer.Option("--resize")] = 1.0,
) -> None:
    """Open a source and describe its first frames (size, intrinsics, depth range), without a network."""
    from services.bridge.core import SourceError, open_source

    try:
        src = open_source(source, resize=resize)
    except (SourceError, OSError) as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2) from None
    with src:
        typer.echo(f"source {source}: {len(src) or 'unknown'} frames per pass at {src.fps:g} fps")
        for f in itertools.islice(src, frames):
            d = f.depth[f.depth > 0]
            rng = f"{d.min() * f.depth_scale:.3f}-{d.max() * f.depth_scale:.3f} m" if d.size else "no depth"
            k = f.intrinsics
            typer.echo(
                f"  seq {f.seq} video={f.video} index={f.frame_index} {k.width}x{k.height} fx={k.fx:.1f} "
                f"fy={k.fy:.1f} cx={k.cx:.1f} cy={k.cy:.1f} depth {rng} ({d.size / f.depth.size:.0%} valid)"
                f" pose={'yes' if f.pose else 'no'}"
            )


@app.command("bench")
def bench(
    seconds: Annotated[float, typer.Option("--seconds", help="throughput phase per run")] = 3.0,
    frames: Annotated[
        int, typer.Option("--frames", help="at most this many frames per throughput phase")
    ] = 2000,
    shm: Annotated[str, typer.Option("--shm", help="on, off or both")] = "both",
    latency_frames: Annotated[int, typer.Option("--latency-frames")] = 90,
    repeats: Annotated[
        int, typer.Option("--repeats", help="run each configuration N times, keep the best")
    ] = 1,
    json_path: Annotated[str | None, typer.Option("--json", help="write the figures as JSON")] = None,
) -> None:
    """The transport benchmark (same as `weaksight bench transport`)."""
    print_transport_bench(seconds, frames, shm, latency_frames, json_path, repeats)


def print_transport_bench(
    seconds: float = 3.0,
    frames: int = 2000,
    shm: str = "both",
    latency_frames: int = 90,
    json_path: str | None = None,
    repeats: int = 1,
) -> dict:
    """Run the transport bench, print its tables, write --json; the umbrella's `bench transport` calls this."""
    from services.bridge.bench import run_transport_bench
    from weaksight.benchutil import print_table, write_report

    modes = {"both": (True, False), "on": (True,), "off": (False,)}
    if shm not in modes:
        console.print(f"[red]--shm: {shm!r} is not one of on, off, both[/red]")
        raise typer.Exit(2)
    res = run_transport_bench(
        frames=frames, seconds=seconds, shm=modes[shm], latency_frames=latency_frames, repeats=repeats
    )
    print_table("transport: 540x960 RGB + 16-bit depth, two processes, loopback", res["rows"])
    print_table("targets (issue 2)", res["targets"])
    write_report(json_path, "transport", res["rows"], {**res["settings"], "targets": res["targets"]})
    return res


def main() -> None:
    app()


if __name__ == "__main__":
    main()
