"""`weaksight router`: a Zenoh router in this Python process (no separate zenohd binary)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from common.bus import BusConfig
from common.cli import ConnectOpt, ListenOpt, ModeOpt, NoMcastOpt
from common.config import ServiceConfig
from common.keys import DEFAULT_PREFIX
from common.service import Service
from weaksight.ops.common import PrefixOpt, bus_config, console, open_bus

DEFAULT_ROUTER_LISTEN = ["tcp/0.0.0.0:7447"]


class RouterService(Service):
    """A Zenoh router in this process, visible to `weaksight status` like any other service."""

    name = "router"

    def loop(self) -> None:
        session = self.bus.session  # type: ignore[attr-defined]
        seen: tuple[int, int] = (-1, -1)
        while not self.stop_event.wait(1.0):
            now = (len(list(session.info.routers_zid())), len(list(session.info.peers_zid())))
            self.counters["routers"], self.counters["peers"] = now
            if now != seen:
                self.log.info("connected: %d router(s), %d peer(s)", *now)
                seen = now


def run_router(cfg: BusConfig, instance: str = "") -> None:
    from common.cli import setup_logging

    setup_logging("INFO")
    bus = open_bus(cfg)
    svc = RouterService(bus, ServiceConfig(instance=instance, bus=cfg))
    zid = str(bus.session.info.zid())
    endpoints = (
        cfg.listen or _endpoints_in_file(cfg.zenoh_config, "listen") or ["tcp/[::]:7447 (zenoh default)"]
    )
    connect = cfg.connect or _endpoints_in_file(cfg.zenoh_config, "connect")
    console.print(f"[bold]weaksight router[/bold] zid={zid}")
    for ep in endpoints:
        console.print(f"  listening on {ep}")
    if connect:
        console.print(f"  connecting to {', '.join(connect)}")
    console.print(f"  multicast scouting {'on' if cfg.multicast_scouting else 'off'}; Ctrl-C to stop")
    try:
        svc.run()
    finally:
        bus.close()


def _endpoints_in_file(path: Path | None, what: str) -> list[str]:
    if path is None:
        return []
    import zenoh

    v = json.loads(zenoh.Config.from_file(str(path)).get_json(f"{what}/endpoints"))
    if isinstance(v, dict):  # per-mode defaults: {"router": [...], "peer": [...]}
        v = v.get("router", [])
    return list(v or [])


def register(app: typer.Typer) -> None:
    @app.command("router")
    def router_cmd(
        listen: ListenOpt = None,
        connect: ConnectOpt = None,
        config: Annotated[
            Path | None,
            typer.Option("--config", "-c", help="Zenoh JSON5 router config (e.g. deploy/router.json5)"),
        ] = None,
        mode: ModeOpt = None,
        no_multicast: NoMcastOpt = False,
        prefix: PrefixOpt = DEFAULT_PREFIX,
        instance: Annotated[str, typer.Option("--instance", help="instance name in `weaksight status`")] = "",
    ) -> None:
        """Run a Zenoh router in this Python process (no separate zenohd binary) until Ctrl-C."""
        if mode not in (None, "router"):
            raise typer.BadParameter("the router always runs in router mode", param_hint="--mode")
        if not listen and config is None:
            listen = DEFAULT_ROUTER_LISTEN
        cfg = bus_config(connect, listen, "router", no_multicast, config, prefix, default_mode="router")
        run_router(cfg, instance)
