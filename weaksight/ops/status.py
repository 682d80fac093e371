"""`weaksight status`: every live service (liveliness tokens) and its status reply, as a table or JSON."""

from __future__ import annotations

import json
import sys
import time
from typing import Annotated, Any

import typer
from rich.live import Live
from rich.table import Table

from common.bus import ZenohBus
from common.codec import CodecError
from common.messages import ServiceStatus
from weaksight.ops.common import BusFlags, console, with_bus_flags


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


def register(app: typer.Typer) -> None:
    @app.command("status")
    @with_bus_flags
    def status_cmd(
        timeout: Annotated[
            float, typer.Option("--timeout", help="seconds to wait for tokens and replies")
        ] = 2.0,
        as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
        watch: Annotated[float, typer.Option("--watch", help="refresh every N seconds (0: once)")] = 0.0,
        *,
        bus_flags: BusFlags,
    ) -> None:
        """List live services (liveliness tokens) and each one's status (uptime, in/out, errors, drops)."""
        bus = bus_flags.open()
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
