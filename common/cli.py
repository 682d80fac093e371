"""CLI plumbing shared by every service: config loading flags and the `run` command.

Every service CLI gets the same options on `run`::

    weaksight <service> run [--config FILE] [--set field=value ...] [--connect EP] [--listen EP]
                            [--mode peer|client|router] [--no-multicast] [--instance NAME] [--print-config]

Commands that talk to a running system (the services' `status`, `rollback`, `fetch`, ...; the operator tools
in weaksight/ops) declare the bus flags once with `@with_bus_flags` (all six, or ``only=`` a subset where a
command has always had fewer) and take them as one `BusFlags`.
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.logging import RichHandler

from common.bus import BusConfig, BusError, ZenohBus
from common.config import ConfigError, ServiceConfig, effective_config_toml, load_config, parse_overrides
from common.keys import DEFAULT_PREFIX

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
ZenohCfgOpt = Annotated[
    Path | None, typer.Option("--zenoh-config", help="Zenoh JSON5 file applied first (TLS, user/password)")
]
PrefixOpt = Annotated[str, typer.Option("--prefix", help="key prefix of the deployment")]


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


# where `status` and `tap` look when given no --connect: the router of `weaksight up deploy/local.toml`
# (a peer keeps retrying an endpoint that is not there, so this costs nothing when no router runs)
LOCAL_ROUTER = "tcp/127.0.0.1:7447"


def tool_connect(connect: list[str] | None, mode: str | None, zenoh_cfg: Path | None) -> list[str] | None:
    """--connect, or the local router for a peer without endpoints of its own (besides multicast scouting)."""
    if connect or zenoh_cfg is not None or mode not in (None, "peer"):
        return connect
    return [LOCAL_ROUTER]


def bus_config(
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    mode: str | None = None,
    no_multicast: bool = False,
    zenoh_cfg: Path | None = None,
    prefix: str = DEFAULT_PREFIX,
    default_mode: str = "peer",
) -> BusConfig:
    """A BusConfig from the common flags. Where a flag is absent, the JSON5 file's value is kept
    (`common.bus.zenoh_config` writes mode and scouting over the file, so we read them back first)."""
    values: dict[str, Any] = {"prefix": prefix, "mode": mode or default_mode}
    if zenoh_cfg is not None:
        if not zenoh_cfg.is_file():
            raise typer.BadParameter(f"{zenoh_cfg} does not exist", param_hint="--zenoh-config")
        import zenoh

        zc = zenoh.Config.from_file(str(zenoh_cfg))
        values["zenoh_config"] = zenoh_cfg
        file_mode = json.loads(zc.get_json("mode"))
        if mode is None and isinstance(file_mode, str):
            values["mode"] = file_mode
        mcast = json.loads(zc.get_json("scouting/multicast/enabled"))
        if isinstance(mcast, bool):
            values["multicast_scouting"] = mcast
        shm = json.loads(zc.get_json("transport/shared_memory/enabled"))
        if isinstance(shm, bool):
            values["shared_memory"] = shm
    if no_multicast:
        values["multicast_scouting"] = False
    if connect:
        values["connect"] = list(connect)
    if listen:
        values["listen"] = list(listen)
    try:
        return BusConfig.model_validate(values)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise typer.BadParameter(f"bus.{where}: {err['msg']} (got {err.get('input')!r})") from None


def open_bus_or_exit(cfg: BusConfig) -> ZenohBus:
    """A ZenohBus, or one red line and exit 2 when Zenoh refuses the config."""
    try:
        return ZenohBus(cfg)
    except BusError as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2) from None


@dataclass(frozen=True)
class BusFlags:
    """The common bus flags as a tool was given them (None / False where absent)."""

    connect: list[str] | None = None
    listen: list[str] | None = None
    mode: str | None = None
    no_multicast: bool = False
    zenoh_config: Path | None = None
    prefix: str = DEFAULT_PREFIX

    def config(self) -> BusConfig:
        """The tool's BusConfig: the local router where no endpoint is given (see tool_connect)."""
        connect = tool_connect(self.connect, self.mode, self.zenoh_config)
        return bus_config(connect, self.listen, self.mode, self.no_multicast, self.zenoh_config, self.prefix)

    def open(self) -> ZenohBus:
        """An open bus (its config is ``bus.config``); exits with one clear line when Zenoh refuses."""
        return open_bus_or_exit(self.config())

    def plain_config(self) -> BusConfig:
        """The flags as they are, without the tools' local-router default or a JSON5 file: what the
        services' own commands connect with (a bad value raises pydantic's ValidationError, a ValueError)."""
        return BusConfig(
            mode=self.mode or "peer",
            connect=list(self.connect or []),
            listen=list(self.listen or []),
            multicast_scouting=not self.no_multicast,
            prefix=self.prefix,
        )


_KW = inspect.Parameter.KEYWORD_ONLY
_BUS_FLAG_PARAMS = (
    inspect.Parameter("connect", _KW, default=None, annotation=ConnectOpt),
    inspect.Parameter("listen", _KW, default=None, annotation=ListenOpt),
    inspect.Parameter("mode", _KW, default=None, annotation=ModeOpt),
    inspect.Parameter("no_multicast", _KW, default=False, annotation=NoMcastOpt),
    inspect.Parameter("zenoh_config", _KW, default=None, annotation=ZenohCfgOpt),
    inspect.Parameter("prefix", _KW, default=DEFAULT_PREFIX, annotation=PrefixOpt),
)
F = TypeVar("F", bound=Callable[..., Any])


def with_bus_flags(command: F | None = None, *, only: tuple[str, ...] | None = None) -> Any:
    """Declare the common bus flags on a typer command, which takes them as one ``bus_flags: BusFlags``.

    ``@with_bus_flags`` declares all six; ``@with_bus_flags(only=("connect", ...))`` the ones named (in the
    usual order), the rest stay at their BusFlags defaults. Typer reads a command's options from its
    signature, so the wrapper shows the command's own parameters followed by the flags, and folds the
    flags back into a BusFlags before calling the command.
    """
    if command is None:
        return functools.partial(with_bus_flags, only=only)
    unknown = set(only or ()) - {p.name for p in _BUS_FLAG_PARAMS}
    if unknown:
        raise ValueError(f"with_bus_flags: only={sorted(unknown)} names no bus flag")
    flag_params = [p for p in _BUS_FLAG_PARAMS if only is None or p.name in only]
    own = [p for p in inspect.signature(command, eval_str=True).parameters.values() if p.name != "bus_flags"]
    params = [*own, *flag_params]

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        flags = BusFlags(**{p.name: kwargs.pop(p.name, p.default) for p in flag_params})
        return command(*args, bus_flags=flags, **kwargs)

    wrapper.__signature__ = inspect.Signature(params, return_annotation=None)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {p.name: p.annotation for p in params}
    return wrapper
