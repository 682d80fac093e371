"""`weaksight trainer ...`: the service, pretraining, offline fine-tuning, the model registry."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any

import typer

from common.cli import BusFlags, add_run_command, console, with_bus_flags
from services.trainer.node import TrainerNode

app = typer.Typer(
    help="Trainer: Depth-Net pretraining, weakly-supervised fine-tuning, model registry.",
    no_args_is_help=True,
    add_completion=False,
)
registry_app = typer.Typer(help="The model registry (local folder).", no_args_is_help=True)
app.add_typer(registry_app, name="registry")


add_run_command(
    app,
    TrainerNode,
    help="Run the trainer: claim TrainJobs, fine-tune, register, announce; serve the registry.",
)

# the registry commands have always taken four of the six bus flags (no --zenoh-config, no --prefix)
bus_flags = with_bus_flags(only=("connect", "listen", "mode", "no_multicast"))
RegistryOpt = Annotated[Path, typer.Option("--registry", "-r", help="registry folder")]
DEFAULT_REGISTRY = Path("runs/trainer/registry")


def _print(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=1, default=str))


class _Progress:
    """A rich progress bar with one task per stage."""

    def __init__(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.p = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]:.3f}"),
            TimeRemainingColumn(),
            console=console,
        )
        self.tasks: dict[str, Any] = {}

    def __call__(self, stage: str, it: int, total: int, loss: float) -> None:
        if stage not in self.tasks:
            self.tasks[stage] = self.p.add_task(stage, total=total, loss=float("nan"))
        self.p.update(self.tasks[stage], completed=it, loss=loss)

    def __enter__(self) -> _Progress:
        self.p.start()
        return self

    def __exit__(self, *a: Any) -> None:
        self.p.stop()


@app.command("pretrain")
def pretrain(
    views: Annotated[Path, typer.Option("--views", help="views folder: <class>/<mesh>.npy (V, H, W) metres")],
    out: Annotated[Path, typer.Option("--out", "-o", help="checkpoint to write")] = Path(
        "runs/trainer/depth_pretrained.pt"
    ),
    arch: Annotated[str, typer.Option(help="lite | paper")] = "lite",
    preset_name: Annotated[str, typer.Option("--preset", help="cpu | paper (ModelNet40 schedule)")] = "cpu",
    iterations: Annotated[int | None, typer.Option(help="override the preset's iterations")] = None,
    batch: Annotated[int | None, typer.Option(help="override the preset's batch size")] = None,
    held_out: Annotated[
        float, typer.Option(help="share of meshes per class held out (no train/test folders)")
    ] = 0.2,
    threads: Annotated[int, typer.Option(help="torch threads (0: default)")] = 0,
) -> None:
    """Pretrain the Depth-Net on virtual depth views (average NLL over all views); reports per-view and
    per-model accuracy on held-out meshes. Use the result as the trainer's `depth_pretrained`."""
    import dataclasses

    import torch

    from common.model.checkpoint import save_checkpoint
    from services.trainer.pretrain import PRETRAIN_PRESETS, load_views, pretrain_depth

    if threads:
        torch.set_num_threads(threads)
    if preset_name not in PRETRAIN_PRESETS:
        console.print(f"[red]--preset: {preset_name!r} is not one of {sorted(PRETRAIN_PRESETS)}[/red]")
        raise typer.Exit(2)
    cfg = PRETRAIN_PRESETS[preset_name]
    cfg = dataclasses.replace(
        cfg,
        held_out_fraction=held_out,
        **({"iterations": iterations} if iterations else {}),
        **({"batch_size": batch} if batch else {}),
    )
    try:
        vs = load_views(views, cfg.held_out_fraction, cfg.seed)
    except ValueError as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2) from None
    console.print(f"{len(vs.classes)} classes, {len(vs.train)} training meshes, {len(vs.test)} held out")
    with _Progress() as prog:
        res = pretrain_depth(vs, arch, cfg, progress=prog)
    save_checkpoint(
        res.model,
        out,
        {
            "kind": "depth-pretrain",
            "views": str(views),
            "rgb_init": "random",
            "depth_init": "views",
            "metrics": res.metrics,
            "config": asdict(cfg),
        },
    )
    _print({"out": str(out), "classes": res.classes, "seconds": round(res.seconds, 1), **res.metrics})


@app.command("pretrain-rgb")
def pretrain_rgb(
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("runs/trainer/rgb_synthetic.pt"),
    arch: Annotated[str, typer.Option(help="lite | paper")] = "lite",
    iterations: Annotated[int, typer.Option()] = 150,
    categories: Annotated[int, typer.Option(help="procedural categories (of 192)")] = 48,
) -> None:
    """Pretrain the RGB-Net on procedural renders (shape x colour x texture) when no ImageNet file exists."""
    from common.model.checkpoint import save_checkpoint
    from common.model.nets import build_model
    from services.trainer.pretrain import RGBPretrainConfig, pretrain_rgb_synthetic

    model = build_model(arch, ["synthetic"])
    with _Progress() as prog:
        m = pretrain_rgb_synthetic(
            model, RGBPretrainConfig(iterations=iterations, num_categories=categories), prog
        )
    save_checkpoint(model, out, {"kind": "rgb-pretrain", "rgb_init": "synthetic", **m})
    _print({"out": str(out), **m})


@app.command("synth-job")
def synth_job(
    out: Annotated[Path, typer.Option("--out", "-o", help="bundle folder to write")] = Path(
        "runs/trainer/synth_job"
    ),
    classes: Annotated[int, typer.Option(help="number of classes")] = 5,
    per_class: Annotated[int, typer.Option()] = 24,
    eta: Annotated[float, typer.Option()] = 1.0,
) -> None:
    """Write a small synthetic job bundle (job.json + crops.npz) for `finetune` and the torchrun entry."""
    from services.trainer.core import save_bundle
    from services.trainer.synthetic import make_synthetic_job

    job, crops = make_synthetic_job([f"class{k}" for k in range(classes)], per_class=per_class, eta=eta)
    save_bundle(out, job, crops)
    _print({"bundle": str(out), "job_id": job.job_id, "samples": len(job.samples)})


@app.command("finetune")
def finetune(
    bundle: Annotated[Path, typer.Option("--bundle", "-b", help="job bundle folder (job.json + crops.npz)")],
    registry: RegistryOpt = DEFAULT_REGISTRY,
    work_dir: Annotated[Path, typer.Option("--work")] = Path("runs/trainer/work"),
    preset_name: Annotated[
        str | None, typer.Option("--preset", help="cpu | gpu (default: the job's)")
    ] = None,
    iterations_scale: Annotated[float, typer.Option()] = 1.0,
    rgb_init: Annotated[str, typer.Option(help="auto | imagenet | synthetic | random")] = "auto",
    imagenet_vgg16: Annotated[Path | None, typer.Option(help="torchvision vgg16 state_dict file")] = None,
    depth_pretrained: Annotated[Path | None, typer.Option(help="checkpoint from `pretrain`")] = None,
    promote: Annotated[bool, typer.Option(help="promote the new version")] = True,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda")] = "auto",
) -> None:
    """Fine-tune offline from a job bundle (three steps), then register (and promote) the model."""
    from services.trainer.core import TrainerCore, TrainerSettings, load_bundle
    from services.trainer.registry import ModelRegistry

    job, crops = load_bundle(bundle)
    if preset_name:
        job = job.model_copy(update={"preset": preset_name})
    settings = TrainerSettings(
        work_dir=work_dir,
        rgb_init=rgb_init,
        imagenet_vgg16_path=imagenet_vgg16,
        depth_pretrained=depth_pretrained,
        iterations_scale=iterations_scale,
        device=device,
    )
    reg = ModelRegistry(registry)
    with _Progress() as prog:
        res = TrainerCore(reg, settings).run_job(job, crops, progress=prog)
    if promote:
        reg.promote(res.record.version)
    _print(
        {
            "version": res.record.version,
            "seconds": round(res.seconds, 1),
            "resumed_from": res.resumed_from,
            "rgb_init": res.record.rgb_init,
            "metrics": res.metrics,
        }
    )


@app.command("keygen")
def keygen(
    key: Annotated[
        Path, typer.Argument(help="private key file to write (its public key goes next to it as .pub)")
    ] = DEFAULT_REGISTRY / "signing.key",
) -> None:
    """Make the ed25519 key pair that signs every registered model. Give the private key to the trainer
    (`signing_key`, default <registry_dir>/signing.key) and the .pub to every recognizer and labeler
    (`model_trust.trusted_keys`)."""
    from common.signing import SignatureError, write_keypair

    try:
        priv, pub = write_keypair(key)
    except (SignatureError, OSError) as e:
        console.print(f"[red]keygen: {e}[/red]")
        raise typer.Exit(2) from None
    console.print(f"private key {priv} (mode 0600, keep it on the trainer's host)")
    console.print(f"public key  {pub}: {pub.read_text().strip()}")


@registry_app.command("list")
def reg_list(registry: RegistryOpt = DEFAULT_REGISTRY) -> None:
    from common.report import print_table
    from services.trainer.registry import ModelRegistry

    reg = ModelRegistry(registry)
    dep = reg.deployed()
    rows = [
        {
            "version": r.version,
            "deployed": "*" if r.version == dep else "",
            "arch": r.arch,
            "classes": len(r.classes),
            "rgb_init": r.rgb_init,
            "job": (r.job_id or "")[:12],
            "parent": r.parent or "",
            "val_acc": r.metrics.get("val_acc", float("nan")),
            "MB": round(r.size_bytes / 2**20, 1),
        }
        for r in reg.list()
    ]
    print_table(f"registry {registry}", rows)


@registry_app.command("show")
def reg_show(
    version: Annotated[str, typer.Argument(help="vNNNN | latest | deployed")],
    registry: RegistryOpt = DEFAULT_REGISTRY,
) -> None:
    from services.trainer.registry import ModelRegistry, RegistryError

    try:
        _print(asdict(ModelRegistry(registry).show(version)))
    except RegistryError as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2) from None


def _announce(rec: Any, action: str, flags: BusFlags) -> None:
    """Tell running recognizers (over the bus) about a promote / rollback done on the registry folder."""
    from common.bus import ZenohBus
    from common.messages import ModelAnnouncement
    from services.trainer.node import announcement

    with ZenohBus(flags.plain_config()) as bus:
        bus.publisher(bus.keys.model_announce(), ModelAnnouncement).put(announcement(rec, bus.keys, action))


@registry_app.command("promote")
@bus_flags
def reg_promote(
    version: Annotated[str, typer.Argument()],
    registry: RegistryOpt = DEFAULT_REGISTRY,
    announce: Annotated[bool, typer.Option(help="publish a ModelAnnouncement on the bus")] = False,
    *,
    bus_flags: BusFlags,
) -> None:
    """Deploy a version. A running trainer's `models/api/promote` queryable does the same and announces."""
    _deploy(registry, "promote", version, announce, bus_flags)


@registry_app.command("rollback")
@bus_flags
def reg_rollback(
    to: Annotated[str | None, typer.Argument(help="version (default: the one deployed before)")] = None,
    registry: RegistryOpt = DEFAULT_REGISTRY,
    announce: Annotated[bool, typer.Option(help="publish a ModelAnnouncement on the bus")] = False,
    *,
    bus_flags: BusFlags,
) -> None:
    """Deploy the version before (or `to`). A running trainer's `models/api/rollback` does the same."""
    _deploy(registry, "rollback", to, announce, bus_flags)


def _deploy(registry: Path, op: str, version: str | None, announce: bool, bus: BusFlags) -> None:
    """promote | rollback in the registry folder, then (if asked) announce the deployed version."""
    from services.trainer.registry import ModelRegistry, RegistryError

    reg = ModelRegistry(registry)
    try:
        rec = reg.promote(version) if op == "promote" else reg.rollback(version)
    except RegistryError as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2) from None
    if announce:
        _announce(rec, "deploy" if op == "promote" else "rollback", bus)
    _print({"deployed": rec.version})


@registry_app.command("fetch")
@bus_flags
def reg_fetch(
    version: Annotated[str, typer.Argument(help="vNNNN | latest | deployed")],
    out: Annotated[Path, typer.Option("--out", "-o")] = Path("model.pt"),
    *,
    bus_flags: BusFlags,
) -> None:
    """Fetch a model from a running trainer over Zenoh (no shared file system), checking its sha256."""
    from common.bus import BusError, ZenohBus
    from common.protocols.registry import RegistryClient

    with ZenohBus(bus_flags.plain_config()) as bus:
        try:
            rec = RegistryClient(bus).fetch_file(bus.keys.model_fetch(version), out)
        except BusError as e:
            console.print(f"[red]{e}[/red]")
            raise typer.Exit(2) from None
    _print({"out": str(out), "version": rec.version, "sha256": rec.sha256, "bytes": rec.size_bytes})


def main() -> None:
    app()


if __name__ == "__main__":
    main()
