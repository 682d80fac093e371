"""CLI plumbing shared by every service: config loading flags and the `run` command.

Every service CLI gets the same options on `run`::

    weaksight <service> run [--config FILE] [--set field=value ...] [--connect EP] [--listen EP]
                            [--mode peer|client|router] [--no-multicast] [--instance NAME] [--print-config]
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.logging import RichHandler

from common.config import ConfigError, ServiceConfig, effective_config_toml, load_config, parse_overrides

C = TypeVar("C", bound=ServiceConfig)
console = Console(stderr=True)

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="TOML config file")]
SetOpt = Annotated[
    list[str] | None, typer.Option("--set", "-s", help="override a field: FIELD=VALUE (repeatable)")
]
ConnectOpt = Annotated[list[str] | None, typer.Option("--connect", "-e", help="zenoh endpoint to connect to")]
ListenOpt = Annotated[list[str] | None, typer.Option("--listen", "-l", help="zenoh endpoint to listen on")]
ModeOpt = Annotated[str | None, typer.Option("--mode", help="zenoh mode: peer, client or router")]
NoMcastOpt = Annotated[bool, typer.Option("--no-multicast", help="switch multicast scouting off")]
InstanceOpt = Annotated[str | None, typer.Option("--instance", help="instance name")]
PrintOpt = Annotated[bool, typer.Option("--print-config", help="print the effective config and exit")]


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(
        level=level.upper(),
        format="%(name)s: %(message)s",
        handlers=[RichHandler(console=console, show_path=False, rich_tracebacks=False)],
        force=True,
    )


def build_config(
    cls: type[C],
    service: str,
    config: Path | None,
    set_: list[str] | None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    mode: str | None = None,
    no_multicast: bool = False,
    instance: str | None = None,
    extra: dict | None = None,
) -> C:
    """Load a service config with CLI precedence; exits with a clear message when it is invalid."""
    try:
        over = parse_overrides(set_ or [])
        bus = over.setdefault("bus", {})
        if connect:
            bus["connect"] = list(connect)
        if listen:
            bus["listen"] = list(listen)
        if mode:
            bus["mode"] = mode
        if no_multicast:
            bus["multicast_scouting"] = False
        if not bus:
            over.pop("bus")
        if instance:
            over["instance"] = instance
        for k, v in (extra or {}).items():
            if v is not None:
                over[k] = v
        return load_config(cls, service, config, over)
    except ConfigError as e:
        console.print(f"[red]{service}: {e}[/red]")
        raise typer.Exit(2) from None


def add_run_command(app: typer.Typer, node_class: Any, help: str = "") -> None:
    """Add the standard `run` command: load ``node_class.config_class``, open the bus, run the node until
    SIGINT/SIGTERM (the service's name in config tables and env vars is ``node_class.name``)."""
    service, cls = node_class.name, node_class.config_class

    @app.command("run", help=help or f"Run the {service} service.")
    def run(
        config: ConfigOpt = None,
        set_: SetOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        no_multicast: NoMcastOpt = False,
        instance: InstanceOpt = None,
        print_config: PrintOpt = False,
    ) -> None:
        cfg = build_config(cls, service, config, set_, connect, listen, mode, no_multicast, instance)
        if print_config:
            sys.stdout.write(effective_config_toml(cfg, service))
            return
        setup_logging(cfg.log_level)
        run_node(node_class, cfg)


def run_node(node_class: Any, cfg: ServiceConfig) -> None:
    """``node_class.from_config(cfg).run()``, then close the bus the node was given (this process owns it)."""
    from common.bus import BusError

    try:
        node = node_class.from_config(cfg)
    except (BusError, ConfigError, ValueError, FileNotFoundError) as e:
        console.print(f"[red]cannot start: {e}[/red]")
        raise typer.Exit(2) from None
    try:
        node.run()
    except Exception as e:
        if node.state != "starting":
            raise
        # setup failed (a store path that is a file, a corrupt database, ...): one clear line, no traceback
        console.print(f"{node.name}: cannot start: {e}", style="red", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    finally:
        # a zenoh session left open at interpreter exit aborts the process; close it while we still can
        node.bus.close()
    if getattr(node, "exit_code", 0):  # a node whose work failed (a bridge whose source broke) says so
        raise typer.Exit(node.exit_code)
