"""What every operator command shares: the consoles, the common bus flags and how they become a BusConfig.

`with_bus_flags` gives a command (`status`, `tap`, `record`, `replay`, `view`) the six bus flags at once and
hands them to it as one `BusFlags`; `BusFlags.open()` is the tool's way from flags to an open bus.
"""

from __future__ import annotations

import functools
import inspect
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from pydantic import ValidationError
from rich.console import Console

from common.bus import BusConfig, BusError, ZenohBus
from common.cli import ConnectOpt, ListenOpt, ModeOpt, NoMcastOpt
from common.keys import DEFAULT_PREFIX

console = Console()
err_console = Console(stderr=True)

ZenohCfgOpt = Annotated[
    Path | None, typer.Option("--zenoh-config", help="Zenoh JSON5 file applied first (TLS, user/password)")
]
PrefixOpt = Annotated[str, typer.Option("--prefix", help="key prefix of the deployment")]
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


def open_bus(cfg: BusConfig) -> ZenohBus:
    try:
        return ZenohBus(cfg)
    except BusError as e:
        err_console.print(f"[red]{e}[/red]")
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
        return open_bus(self.config())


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


def with_bus_flags(command: F) -> F:
    """Declare the common bus flags on a typer command, which takes them as one ``bus_flags: BusFlags``.

    Typer reads a command's options from its signature, so the wrapper shows the command's own parameters
    followed by the six flags, and folds the flags back into a BusFlags before calling the command.
    """
    own = [p for p in inspect.signature(command, eval_str=True).parameters.values() if p.name != "bus_flags"]
    params = [*own, *_BUS_FLAG_PARAMS]

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        flags = BusFlags(**{p.name: kwargs.pop(p.name, p.default) for p in _BUS_FLAG_PARAMS})
        return command(*args, bus_flags=flags, **kwargs)

    wrapper.__signature__ = inspect.Signature(params, return_annotation=None)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {p.name: p.annotation for p in params}
    return wrapper  # type: ignore[return-value]
