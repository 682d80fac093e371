"""Operator commands: `weaksight router`, `weaksight up`, `weaksight status`, `weaksight tap`.

Each takes the common bus flags (``--connect``, ``--listen``, ``--mode``, ``--no-multicast``) plus
``--zenoh-config`` (a Zenoh JSON5 file applied first: TLS, user/password) and ``--prefix``.
"""

from __future__ import annotations

import json
import math
import shlex
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from pydantic import BaseModel, ValidationError
from rich.console import Console
from rich.live import Live
from rich.table import Table

from common.bus import BusConfig, BusError, ZenohBus
from common.cli import ConnectOpt, ListenOpt, ModeOpt, NoMcastOpt
from common.codec import ENCODING_PREFIX, CodecError
from common.config import ServiceConfig
from common.keys import DEFAULT_PREFIX
from common.messages import MESSAGE_TYPES, ServiceStatus
from common.service import Service

console = Console()
err_console = Console(stderr=True)

ZenohCfgOpt = Annotated[
    Path | None, typer.Option("--zenoh-config", help="Zenoh JSON5 file applied first (TLS, user/password)")
]
PrefixOpt = Annotated[str, typer.Option("--prefix", help="key prefix of the deployment")]
DEFAULT_ROUTER_LISTEN = ["tcp/0.0.0.0:7447"]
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


# ------------------------------------------------------------------------------------------------
# router
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# status
# ------------------------------------------------------------------------------------------------


def collect_status(bus: ZenohBus, timeout: float = 2.0) -> list[dict[str, Any]]:
    """One row per live service: its liveliness token, and its status reply (or why there is none).

    One wildcard query asks every status queryable at once, so the time is one round trip, not one per service.
    """
    prefix = bus.keys.prefix
    tokens = bus.alive(bus.keys.alive(), timeout=timeout)
    replies: dict[tuple[str, str], dict[str, Any]] = {}
    errors: list[str] = []
    try:
        for key, data, err in bus.request_raw(bus.keys.status(), None, timeout):
            if err or data is None:
                errors.append(err)
                continue
            try:
                st = bus.codec.decode(data, ServiceStatus)
            except CodecError as e:
                errors.append(f"{key}: {e}")
                continue
            replies[(st.service, st.instance)] = st.model_dump(mode="json")
    except Exception as e:  # noqa: BLE001 - the tokens alone are still worth showing
        errors.append(f"status query failed: {e}")
    rows = []
    for key in tokens:
        service, instance = key[len(prefix) + 1 :].split("/")[1:3]
        row: dict[str, Any] = {"service": service, "instance": instance, "key": key}
        if (service, instance) in replies:
            row.update(replies.pop((service, instance)))
        else:
            row.update(state="no status", last_error="; ".join(errors) or f"no reply within {timeout:g} s")
        rows.append(row)
    for (service, instance), st in replies.items():  # answered, but its token has not reached us (yet)
        rows.append({"key": "", **st, "service": service, "instance": instance})
    return sorted(rows, key=lambda r: (r["service"], r["instance"]))


def _uptime(s: float | None) -> str:
    if s is None:
        return ""
    s = int(s)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def status_table(rows: list[dict[str, Any]]) -> Table:
    t = Table(title=f"weaksight services ({len(rows)} live)", caption=time.strftime("%H:%M:%S"))
    cols = ["service", "instance", "host", "state", "uptime", "in", "out", "errors", "dropped", "skipped"]
    for c in cols:
        t.add_column(
            c, justify="right" if c in ("uptime", "in", "out", "errors", "dropped", "skipped") else "left"
        )
    t.add_column("last error", overflow="fold", max_width=50)
    for r in rows:
        t.add_row(
            r["service"],
            r["instance"],
            r.get("host", ""),
            r.get("state", ""),
            _uptime(r.get("uptime_s")),
            str(r.get("messages_in", "")),
            str(r.get("messages_out", "")),
            str(r.get("errors", "")),
            str(r.get("dropped", "")),
            str(r.get("skipped", "")),
            r.get("last_error", "") or "",
        )
    return t


# ------------------------------------------------------------------------------------------------
# tap
# ------------------------------------------------------------------------------------------------


def summarise(value: Any, width: int = 6) -> Any:
    """A printable, JSON-able digest of a decoded message: arrays as shape/dtype/min/max, long lists cut."""
    if isinstance(value, np.ndarray):
        out: dict[str, Any] = {"shape": list(value.shape), "dtype": str(value.dtype)}
        if value.size and value.dtype.kind in "biuf":
            out["min"], out["max"] = value.min().item(), value.max().item()
        return "ndarray(" + ", ".join(f"{k}={v}" for k, v in out.items()) + ")"
    if isinstance(value, BaseModel):
        return {k: summarise(getattr(value, k), width) for k in type(value).model_fields}
    if isinstance(value, dict):
        items = list(value.items())
        out = {str(k): summarise(v, width) for k, v in items[: width * 4]}
        if len(items) > width * 4:
            out["..."] = f"{len(items) - width * 4} more"
        return out
    if isinstance(value, list | tuple):
        if value and all(isinstance(x, int | float) for x in value) and len(value) <= 16:
            return [round(x, 4) if isinstance(x, float) else x for x in value]
        head = [summarise(x, width) for x in value[:width]]
        if len(value) > width:
            head.append(f"... {len(value) - width} more ({len(value)} in all)")
        return head
    if isinstance(value, bytes | bytearray | memoryview):
        return f"<{len(value)} bytes>"
    if isinstance(value, str) and len(value) > 120:
        return value[:117] + "..."
    if isinstance(value, float):
        return round(value, 6)
    return value


def parse_encoding(encoding: str) -> tuple[str, int] | None:
    """'application/msgpack;weaksight/Frame/1' -> ('Frame', 1); None for anything else."""
    if not encoding.startswith(ENCODING_PREFIX + "/"):
        return None
    parts = encoding[len(ENCODING_PREFIX) + 1 :].split("/")
    try:
        return parts[0], int(parts[1])
    except (IndexError, ValueError):
        return None


def describe_sample(key: str, payload: bytes, encoding: str, codec: Any) -> dict[str, Any]:
    """Decode one sample by its encoding into a summary dict; what cannot be decoded is described, not raised."""
    out: dict[str, Any] = {"key": key, "encoding": encoding, "bytes": len(payload)}
    parsed = parse_encoding(encoding)
    if parsed is not None:
        kind, version = parsed
        cls = MESSAGE_TYPES.get(kind)
        out["kind"] = kind
        if cls is None:
            out["error"] = f"unknown message kind {kind!r} (schema version {version})"
            return out
        try:
            out["message"] = summarise(codec.decode(payload, cls))
        except CodecError as e:
            out["error"] = str(e)
        return out
    if encoding.startswith(("text/", "application/json", "zenoh/string")):
        text = payload.decode(errors="replace")
        out["text"] = text if len(text) <= 200 else text[:200] + "..."
    return out


@dataclass
class KeyRate:
    times: deque = field(default_factory=lambda: deque(maxlen=10_000))
    sizes: deque = field(default_factory=lambda: deque(maxlen=10_000))
    count: int = 0
    total_bytes: int = 0
    lost: int = 0
    last_seq: dict[str, int] = field(default_factory=dict)
    latency_ms: deque = field(default_factory=lambda: deque(maxlen=1000))
    kind: str = ""

    def add(self, t: float, size: int, pid: str, seq: int, sent: float, kind: str) -> None:
        self.times.append(t)
        self.sizes.append(size)
        self.count += 1
        self.total_bytes += size
        self.kind = kind or self.kind
        if seq >= 0:
            last = self.last_seq.get(pid)
            if last is not None and seq > last + 1:
                self.lost += seq - last - 1
            self.last_seq[pid] = seq
        if sent > 0:
            self.latency_ms.append((t - sent) * 1000)

    def window(self, now: float, span: float) -> tuple[float, float, float]:
        """(rate Hz, MB/s, mean size bytes) over the last `span` seconds."""
        idx = [i for i, t in enumerate(self.times) if t >= now - span]
        if not idx:
            return 0.0, 0.0, 0.0
        n = len(idx)
        mean = sum(self.sizes[i] for i in idx) / n
        first, last = self.times[idx[0]], self.times[idx[-1]]
        rate = (n - 1) / (last - first) if n > 1 and last > first else 0.0
        return rate, rate * mean / 1e6, mean


def hz_table(rates: dict[str, KeyRate], now: float, span: float) -> Table:
    t = Table(title=f"rates over the last {span:g} s")
    for c in ("key", "kind", "Hz", "MB/s", "mean size", "count", "lost", "latency ms (median)"):
        t.add_column(c, justify="left" if c in ("key", "kind") else "right")
    for key, r in sorted(rates.items()):
        rate, mbs, mean = r.window(now, span)
        lat = f"{float(np.median(r.latency_ms)):.2f}" if r.latency_ms else ""
        t.add_row(key, r.kind, f"{rate:.2f}", f"{mbs:.2f}", f"{mean:,.0f}", str(r.count), str(r.lost), lat)
    return t


def tap_stream(
    bus: ZenohBus,
    keyexpr: str,
    count: int | None = None,
    hz: bool = False,
    duration: float | None = None,
    span: float = 5.0,
    out: Console | None = None,
    as_json: bool = False,
    stop: threading.Event | None = None,
) -> dict[str, KeyRate]:
    """Print samples on `keyexpr` (or, with `hz`, a live rate table) until count/duration/stop."""
    from common.bus import _unpack_attachment

    out = out or console
    stop = stop or threading.Event()
    inbox: deque = deque(maxlen=1 if hz else 64)  # keep-latest: a slow terminal never backs up the stream
    rates: dict[str, KeyRate] = {}
    skipped = [0]  # samples that arrived faster than we could print them
    cond = threading.Condition()

    def on_sample(sample: Any) -> None:  # zenoh thread: stats and copy only
        t = time.time()
        key = str(sample.key_expr)
        att = sample.attachment
        pid, seq, sent = _unpack_attachment(att.to_bytes() if att else None)
        enc = str(sample.encoding)
        parsed = parse_encoding(enc)
        payload = b"" if hz else sample.payload.to_bytes()  # --hz needs sizes only: no copy of 2.6 MB frames
        size = len(sample.payload) if hz else len(payload)
        with cond:
            rates.setdefault(key, KeyRate()).add(t, size, pid, seq, sent, parsed[0] if parsed else enc)
            if not hz:
                if len(inbox) == inbox.maxlen:
                    skipped[0] += 1
                inbox.append((key, payload, enc, seq, t, sent))
            cond.notify_all()

    sub = bus.session.declare_subscriber(keyexpr, on_sample)
    deadline = None if duration is None else time.monotonic() + duration
    printed = 0
    try:
        if hz:
            with Live(hz_table(rates, time.time(), span), console=out, refresh_per_second=2) as live:
                while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                    with cond:
                        got = sum(r.count for r in rates.values())
                    if count is not None and got >= count:
                        break
                    time.sleep(0.5)
                    with cond:
                        live.update(hz_table(rates, time.time(), span))
        else:
            while not stop.is_set() and (count is None or printed < count):
                if deadline is not None and time.monotonic() >= deadline:
                    break
                with cond:
                    if not inbox:
                        cond.wait(0.2)
                    if not inbox:
                        continue
                    key, payload, enc, seq, t, sent = inbox.popleft()
                info = describe_sample(key, payload, enc, bus.codec)
                info["seq"] = seq
                if sent > 0:
                    info["latency_ms"] = round((t - sent) * 1000, 3)
                printed += 1
                if as_json:
                    out.print(json.dumps(info, default=str), markup=False, highlight=False, soft_wrap=True)
                else:
                    _print_sample(out, info)
    finally:
        sub.undeclare()
    if skipped[0] and not as_json:
        out.print(
            f"[yellow]{printed} shown; {skipped[0]} skipped (arrived faster than they could be printed)[/yellow]"
        )
    return rates


def _print_sample(out: Console, info: dict[str, Any]) -> None:
    head = f"[bold cyan]{info['key']}[/bold cyan]  {info.get('kind', info['encoding'])}  {info['bytes']:,} B"
    if info.get("seq", -1) >= 0:
        head += f"  seq={info['seq']}"
    if "latency_ms" in info:
        head += f"  latency={info['latency_ms']:.2f} ms"
    out.print(head)
    if "error" in info:
        out.print(f"  [red]cannot decode: {info['error']}[/red]")
    elif "message" in info:
        for line in _format_fields(info["message"], 1):
            out.print(line, markup=False, highlight=False)
    elif "text" in info:
        out.print(f"  {info['text']}", markup=False)
    else:
        out.print(f"  <{info['bytes']} bytes, encoding {info['encoding'] or 'none'}>", markup=False)
    out.print("---")


def _format_fields(value: Any, indent: int) -> list[str]:
    pad = "  " * indent
    lines: list[str] = []
    if isinstance(value, dict):
        for k, v in value.items():
            if isinstance(v, dict) and v or isinstance(v, list) and v and isinstance(v[0], dict):
                lines.append(f"{pad}{k}:")
                lines += _format_fields(v, indent + 1)
            else:
                lines.append(f"{pad}{k}: {v}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            if isinstance(v, dict):
                lines.append(f"{pad}[{i}]")
                lines += _format_fields(v, indent + 1)
            else:
                lines.append(f"{pad}{v}")
    else:
        lines.append(f"{pad}{value}")
    return lines


# ------------------------------------------------------------------------------------------------
# registration
# ------------------------------------------------------------------------------------------------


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

    @app.command("up")
    def up_cmd(
        launch_file: Annotated[Path, typer.Argument(help="launch file, e.g. deploy/local.toml")],
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        no_multicast: NoMcastOpt = False,
        run_dir: Annotated[Path | None, typer.Option("--run-dir", help="where child logs go")] = None,
        only: Annotated[list[str] | None, typer.Option("--only", help="start only these services")] = None,
        no_router: Annotated[
            bool, typer.Option("--no-router", help="do not start the launch file's router")
        ] = False,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="print the commands and exit")] = False,
    ) -> None:
        """Start the services of a launch file as OS processes, show them live, restart crashed ones."""
        from weaksight.launcher import Launcher, LaunchError, launcher_table

        try:
            launcher = Launcher.from_file(
                launch_file,
                run_dir=run_dir,
                only=[n for item in only for n in item.split(",") if n] if only else None,
                router=not no_router,
                bus_flags={"connect": connect, "listen": listen, "mode": mode, "no_multicast": no_multicast},
            )
        except LaunchError as e:
            err_console.print(f"[red]up: {e}[/red]")
            raise typer.Exit(2) from None
        if dry_run:
            for c in launcher.children:
                env = " ".join(f"{k}={v}" for k, v in c.spec.env.items())
                console.print(f"[bold]{c.spec.name}[/bold] (restart={c.spec.restart}) {env}", highlight=False)
                console.print(
                    "  " + shlex.join(c.spec.command), markup=False, highlight=False, soft_wrap=True
                )
            return
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        console.print(f"logs in {launcher.run_dir}")
        try:
            launcher.start()
            caption = f"logs in {launcher.run_dir}; Ctrl-C stops everything"
            with Live(
                launcher_table(launcher.state(), caption), console=console, refresh_per_second=2
            ) as live:
                while not stop.wait(0.5):
                    live.update(launcher_table(launcher.state(), caption))
        except KeyboardInterrupt:
            pass
        except LaunchError as e:
            err_console.print(f"[red]up: {e}[/red]")
        finally:
            console.print("stopping...")
            launcher.stop()
            console.print(launcher_table(launcher.state()))

    @app.command("status")
    def status_cmd(
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        no_multicast: NoMcastOpt = False,
        zenoh_config: ZenohCfgOpt = None,
        prefix: PrefixOpt = DEFAULT_PREFIX,
        timeout: Annotated[
            float, typer.Option("--timeout", help="seconds to wait for tokens and replies")
        ] = 2.0,
        as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
        watch: Annotated[float, typer.Option("--watch", help="refresh every N seconds (0: once)")] = 0.0,
    ) -> None:
        """List live services (liveliness tokens) and each one's status (uptime, in/out, errors, drops)."""
        connect = tool_connect(connect, mode, zenoh_config)
        cfg = bus_config(connect, listen, mode, no_multicast, zenoh_config, prefix)
        bus = open_bus(cfg)
        try:
            if watch > 0 and not as_json:
                with Live(
                    status_table(collect_status(bus, timeout)), console=console, auto_refresh=False
                ) as live:
                    while True:
                        time.sleep(watch)
                        live.update(status_table(collect_status(bus, timeout)), refresh=True)
            while True:
                rows = collect_status(bus, timeout)
                if as_json:
                    sys.stdout.write(json.dumps(rows, indent=1, default=str) + "\n")
                    sys.stdout.flush()
                else:
                    console.print(status_table(rows))
                if watch <= 0:
                    break
                time.sleep(watch)
        except KeyboardInterrupt:
            pass
        finally:
            bus.close()

    @app.command("tap")
    def tap_cmd(
        keyexpr: Annotated[
            str, typer.Argument(help="key expression, e.g. 'weaksight/cam/*/semantic' or 'weaksight/**'")
        ],
        hz: Annotated[bool, typer.Option("--hz", help="show rates and sizes instead of messages")] = False,
        count: Annotated[int | None, typer.Option("--count", "-n", help="stop after N samples")] = None,
        duration: Annotated[float | None, typer.Option("--duration", help="stop after S seconds")] = None,
        as_json: Annotated[bool, typer.Option("--json", help="one JSON summary per sample")] = False,
        window: Annotated[float, typer.Option("--window", help="rate window in seconds (--hz)")] = 5.0,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        no_multicast: NoMcastOpt = False,
        zenoh_config: ZenohCfgOpt = None,
        prefix: PrefixOpt = DEFAULT_PREFIX,
    ) -> None:
        """Print a readable summary of any stream (like `ros2 topic echo` / `ros2 topic hz`)."""
        if count is not None and count <= 0:
            raise typer.BadParameter(f"{count} must be positive", param_hint="--count")
        if not math.isfinite(window) or window <= 0:
            raise typer.BadParameter(f"{window} must be a positive number of seconds", param_hint="--window")
        connect = tool_connect(connect, mode, zenoh_config)
        cfg = bus_config(connect, listen, mode, no_multicast, zenoh_config, prefix)
        bus = open_bus(cfg)
        try:
            tap_stream(bus, keyexpr, count=count, hz=hz, duration=duration, span=window, as_json=as_json)
        except KeyboardInterrupt:
            pass
        except bus._z.ZError as e:  # e.g. a malformed key expression
            err_console.print(f"[red]tap {keyexpr!r}: {str(e).split(' at ')[0]}[/red]")
            raise typer.Exit(2) from None
        finally:
            bus.close()


def main() -> None:
    """`python -m weaksight.ops ...`: the operator commands without importing every service (fast start)."""
    app = typer.Typer(add_completion=False, no_args_is_help=True)
    register(app)
    app()


if __name__ == "__main__":
    main()
