"""The `weaksight` command: one typer app with a sub-app per service plus the tools around them."""

from __future__ import annotations

import importlib
import json
import sys
from typing import Annotated

import typer

app = typer.Typer(
    name="weaksight",
    help="Weakly-supervised RGB-D object detection and recognition as Zenoh microservices.",
    no_args_is_help=True,
    add_completion=False,
)

# (sub-command, module, attribute): imported on start; a module that fails to import is reported, not fatal
SUB_APPS = [
    ("bridge", "services.bridge.cli", "app", "Sensor bridge: publish RGB-D frames."),
    ("segmenter", "services.segmenter.cli", "app", "Segmenter: 3D objectness proposals."),
    ("recognizer", "services.recognizer.cli", "app", "Recognizer: two-stream DCNN semantic results."),
    ("labeler", "services.labeler.cli", "app", "Labeler: proposal store, labelling, GPC propagation, jobs."),
    ("trainer", "services.trainer.cli", "app", "Trainer: pretraining, fine-tuning, model registry."),
    ("synth", "synth.cli", "app", "Synthetic industrial RGB-D world and virtual depth views."),
    ("eval", "evaluation.cli", "app", "Score recorded videos against ground truth."),
    ("bench", "bench.cli", "app", "Benchmarks: every service, one report."),
]
COMMANDS = [
    ("weaksight.ops", "register"),  # router, up, status, tap
    ("weaksight.demo", "register"),  # demo
    ("weaksight.record", "register"),  # record
    ("weaksight.replay", "register"),  # replay
    ("weaksight.view", "register"),  # view
    ("weaksight.foxglove_export", "register"),  # export foxglove
    ("weaksight.graph", "register"),  # graph
]


def _broken(name: str, err: BaseException) -> typer.Typer:
    sub = typer.Typer(help=f"(unavailable: {err})")

    @sub.callback(invoke_without_command=True)
    def _fail() -> None:
        typer.echo(f"weaksight {name}: could not load ({type(err).__name__}: {err})", err=True)
        raise typer.Exit(1)

    return sub


for name, module, attr, help_text in SUB_APPS:
    try:
        sub_app = getattr(importlib.import_module(module), attr)
    except Exception as e:  # noqa: BLE001 - keep the rest of the CLI usable
        sub_app = _broken(name, e)
    app.add_typer(sub_app, name=name, help=help_text)

for module, fn in COMMANDS:
    try:
        getattr(importlib.import_module(module), fn)(app)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise


@app.command()
def schema(
    message: Annotated[str | None, typer.Argument(help="one message kind, e.g. Frame")] = None,
) -> None:
    """Print the JSON Schema of every bus message (or one), for tools in other languages."""
    from common.messages import MESSAGE_TYPES, SCHEMA_VERSION
    from common.recording import message_schema  # the same schema recordings carry per channel

    kinds = [message] if message else list(MESSAGE_TYPES)
    out = {"schema_version": SCHEMA_VERSION, "messages": {}}
    for k in kinds:
        if k not in MESSAGE_TYPES:
            typer.echo(f"schema: unknown message {k!r}; known: {', '.join(MESSAGE_TYPES)}", err=True)
            raise typer.Exit(2)
        out["messages"][k] = message_schema(MESSAGE_TYPES[k])
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
