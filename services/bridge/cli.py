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
    run_node(BridgeNode, cfg)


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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
