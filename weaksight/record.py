"""`weaksight record`: write what goes over the bus into MCAP files (format: common/recording.py).

Threads: Zenoh's receive threads only copy the sample into our bounded queue and return (never blocked: when
the queue is full the sample is dropped and counted as a recorder drop); one writer thread (the caller of
`Recorder.run`) writes MCAP; a status thread queries every service's status queryable now and then (its
replies become ``status/<service>/<instance>`` channels, and each service's config a metadata record).

    weaksight record -o runs/rec.mcap --camera c0          # frames, proposals, semantic results of c0
    weaksight record 'weaksight/**' --split-size 1024 --foxglove
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from common.config import ServiceConfig
from common.recorder import (
    COMPRESSIONS,
    DEFAULT_CHUNK_BYTES,
    DEFAULT_COMPRESSION,
    DEFAULT_STATUS_S,
    Recorder,
    RecorderService,
    default_keys,
    print_summary,
)
from weaksight.ops.common import BusFlags, with_bus_flags


def _foxglove():
    from weaksight.foxglove_export import FoxgloveConverter

    return FoxgloveConverter()


def register(app: typer.Typer) -> None:
    @app.command("record")
    @with_bus_flags
    def record_cmd(
        keyexprs: Annotated[
            list[str] | None, typer.Argument(help="key expressions (default: every stream of --camera)")
        ] = None,
        out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file to write")] = Path(
            "runs/recording.mcap"
        ),
        camera: Annotated[
            str, typer.Option("--camera", help="camera whose streams to record ('*': all)")
        ] = "*",
        split_size: Annotated[
            float | None, typer.Option("--split-size", help="start a new file every N MB")
        ] = None,
        split_duration: Annotated[
            float | None, typer.Option("--split-duration", help="start a new file every N seconds")
        ] = None,
        duration: Annotated[float | None, typer.Option("--duration", help="stop after N seconds")] = None,
        compression: Annotated[
            str, typer.Option("--compression", help="none | lz4 | zstd (per chunk)")
        ] = DEFAULT_COMPRESSION,
        chunk_kb: Annotated[
            int, typer.Option("--chunk-kb", help="MCAP chunk size in KiB")
        ] = DEFAULT_CHUNK_BYTES // 1024,
        status_every: Annotated[
            float, typer.Option("--status-every", help="record every service's status every N s (0: never)")
        ] = DEFAULT_STATUS_S,
        foxglove: Annotated[
            bool, typer.Option("--foxglove", help="add Foxglove image/annotation/cloud channels")
        ] = False,
        instance: Annotated[str, typer.Option("--instance", help="instance name in `weaksight status`")] = "",
        *,
        bus_flags: BusFlags,
    ) -> None:
        """Record bus traffic into MCAP (exact payloads, one channel per key); Ctrl-C or SIGTERM closes cleanly."""
        from common.cli import setup_logging

        if compression not in COMPRESSIONS:
            raise typer.BadParameter(
                f"{compression!r} is not one of {', '.join(COMPRESSIONS)}", param_hint="--compression"
            )
        for name, v in (
            ("--split-size", split_size),
            ("--split-duration", split_duration),
            ("--duration", duration),
        ):
            if v is not None and v <= 0:
                raise typer.BadParameter(f"{v} must be positive", param_hint=name)
        setup_logging("INFO")
        bus = bus_flags.open()
        try:
            rec = Recorder(
                bus,
                out,
                keyexprs or default_keys(bus_flags.prefix, camera),
                split_bytes=int(split_size * 1e6) if split_size else None,
                split_s=split_duration,
                compression=compression,
                chunk_bytes=chunk_kb * 1024,
                status_s=status_every or None,
                converter=_foxglove() if foxglove else None,
            )
            svc = RecorderService(bus, ServiceConfig(instance=instance, bus=bus.config), rec, duration)
            svc.run()  # SIGINT/SIGTERM stop the loop; the file is drained, closed and fsynced
            print_summary(rec)
        finally:
            bus.close()


def main() -> None:
    """`python -m weaksight.record ...`: the recorder without importing every service (fast start)."""
    app = typer.Typer(add_completion=False)
    register(app)
    app()


if __name__ == "__main__":
    main()
