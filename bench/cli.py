"""`weaksight bench ...`: every service's benchmark behind one command, each printing a table and, with
`--json PATH`, writing its figures with the machine, versions and settings used. `bench all` runs them in
turn and writes one report."""

from __future__ import annotations

import importlib
import inspect
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from common.report import console, print_table, write_report

app = typer.Typer(
    help="Benchmarks; each prints a table and writes JSON with --json PATH.", no_args_is_help=True
)

# name -> (module, function, what it measures)
BENCHES: dict[str, tuple[str, str, str]] = {
    "transport": ("bench.transport", "run_transport_bench", "QHD frames between two processes"),
    "synth": ("bench.synth", "run_synth_bench", "rendering a 540x960 frame with ground truth"),
    "segmenter": ("bench.segmenter", "run_segmenter_bench", "per-frame segmentation vs DBSCAN"),
    "recognizer": ("bench.recognizer", "run_recognizer_bench", "proposals/s, paper and lite nets"),
    "gpc": ("bench.gpc", "run_gpc_bench", "EP-GPC fit + propagation at the paper's scale"),
    "trainer": ("bench.trainer", "run_trainer_bench", "training samples/s and the CPU preset"),
    "labeler-store": ("bench.labeler_store", "run_labeler_store_bench", "durable proposal ingest"),
    "record": ("bench.record", "run_record_bench", "MCAP recorder CPU and drops, one camera at 10 fps"),
    "pipeline": ("bench.pipeline", "run_pipeline_bench", "bridge -> segmenter -> recognizer, N cameras"),
    "live-first": (
        "bench.pipeline",
        "run_live_first_bench",
        "the live pipeline at 10 fps beside a labeler's feature recompute, live-first off and on",
    ),
    "gpu": (
        "bench.gpu",
        "run_gpu_bench",
        "paper nets fp32/fp16, paper training, GPC, paper pipeline on --device",
    ),
}

JsonOpt = Annotated[Path | None, typer.Option("--json", help="write the figures as JSON here")]
DeviceOpt = Annotated[
    str | None, typer.Option("--device", help="torch device where the benchmark takes one (cpu, cuda)")
]
QuickOpt = Annotated[
    bool, typer.Option("--quick", help="a small, fast run (smoke test), not the target figures")
]


def _flatten(prefix: str, obj: Any, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif not isinstance(obj, list):
        out[prefix] = obj


def show(name: str, figures: dict) -> None:
    """Print a benchmark's figures: its `rows` (if any) as a table, and every other scalar as key/value."""
    rows = figures.get("rows") if isinstance(figures, dict) else None
    if rows:
        print_table(f"bench {name}", rows)
    for key, val in figures.items():
        if key != "rows" and isinstance(val, list) and val and isinstance(val[0], dict):
            print_table(f"bench {name}: {key}", val)
    scalars: dict[str, Any] = {}
    _flatten("", {k: v for k, v in figures.items() if k != "rows"}, scalars)
    if scalars:
        print_table(f"bench {name}: summary", [{"figure": k, "value": v} for k, v in scalars.items()])


def run_one(name: str, quick: bool, device: str | None = None) -> dict:
    module, fn_name, _ = BENCHES[name]
    fn = getattr(importlib.import_module(module), fn_name)
    params = inspect.signature(fn).parameters
    kwargs: dict[str, Any] = {"quick": quick} if "quick" in params else {}
    if device is not None:
        if "device" not in params:
            raise typer.BadParameter(f"bench {name} runs on the CPU only", param_hint="--device")
        kwargs["device"] = device
    t0 = time.perf_counter()
    figures = fn(**kwargs)
    figures = dict(figures) if isinstance(figures, dict) else {"result": figures}
    figures.setdefault("bench_wall_s", round(time.perf_counter() - t0, 2))
    return figures


def _make_command(name: str, doc: str) -> None:
    def command(json: JsonOpt = None, quick: QuickOpt = False, device: DeviceOpt = None) -> None:
        figures = run_one(name, quick, device)
        show(name, figures)
        write_report(json, name, figures, {"quick": quick, "device": device})

    command.__doc__ = f"Benchmark: {doc}."
    app.command(name)(command)


for _name, (_m, _f, _doc) in BENCHES.items():
    _make_command(_name, _doc)


@app.command("chaos")
def bench_chaos(
    json: JsonOpt = None,
    quick: Annotated[bool, typer.Option("--quick", help="1,000 payloads per key (CI), not 10,000")] = False,
    per_key: Annotated[int | None, typer.Option("--per-key", help="malformed payloads per input key")] = None,
) -> None:
    """Benchmark: malformed payloads on every input key of running services (counted, bounded, survived)."""
    from bench.chaos import run_chaos_bench

    t0 = time.perf_counter()
    figures = run_chaos_bench(quick=quick, per_key=per_key)
    figures["bench_wall_s"] = round(time.perf_counter() - t0, 2)
    show("chaos", figures)
    write_report(json, "chaos", figures, {"quick": quick, "per_key": figures["per_key"]})
    if not figures["all_ok"]:
        raise typer.Exit(1)


@app.command("all")
def bench_all(
    json: JsonOpt = Path("runs/bench.json"),
    quick: QuickOpt = False,
    only: Annotated[list[str] | None, typer.Option(help="run only these benchmarks")] = None,
) -> None:
    """Run every service benchmark in turn and write one report."""
    results: dict[str, Any] = {}
    import torch

    # the GPU benchmark belongs to a GPU machine (bench/gpu.sh); elsewhere `bench gpu --device cpu` runs it
    default = [n for n in BENCHES if n != "gpu" or torch.cuda.is_available()]
    for name in only or default:
        console.rule(f"bench {name}")
        try:
            results[name] = run_one(name, quick)
            show(name, results[name])
        except Exception as e:  # one failing benchmark does not hide the others
            console.print(f"[red]bench {name} failed: {type(e).__name__}: {e}[/red]")
            results[name] = {"error": f"{type(e).__name__}: {e}"}
    write_report(json, "all", results, {"quick": quick, "benches": only or default})


def _add_flow() -> None:
    from bench.flow import app as flow_app

    app.add_typer(
        flow_app, name="flow", help="Reliable delivery: `burst` (2,000 messages), `restart` (kill -9)."
    )


_add_flow()
