"""`weaksight demo`: the paper's experiment end to end on the synthetic world (see weaksight/demo/flow.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def demo(
        config: Annotated[Path | None, typer.Option("--config", "-c", help="demo TOML (scale knobs)")] = None,
        out: Annotated[Path | None, typer.Option("--out", help="output folder (default runs/demo)")] = None,
        set_: Annotated[list[str] | None, typer.Option("--set", "-s", help="override FIELD=VALUE")] = None,
        seeds: Annotated[
            int, typer.Option("--seeds", help="run N world seeds (seed, seed+1, ...): mean and spread")
        ] = 1,
    ) -> None:
        """Generate data, run every service over Zenoh, label 1%, propagate, train, hot-swap, score."""
        from weaksight.demo.flow import run_demo_cli

        run_demo_cli(config, out, set_ or [], seeds)
