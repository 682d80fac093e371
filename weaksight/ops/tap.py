"""`weaksight tap`: a readable summary of any stream, or its rates (like `ros2 topic echo` / `ros2 topic hz`)."""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import typer
from pydantic import BaseModel
from rich.console import Console
from rich.live import Live
from rich.table import Table

from common.bus import ZenohBus
from common.codec import CodecError
from common.messages import MESSAGE_TYPES
from common.recording import parse_encoding
from weaksight.ops.common import BusFlags, console, err_console, with_bus_flags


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


def register(app: typer.Typer) -> None:
    @app.command("tap")
    @with_bus_flags
    def tap_cmd(
        keyexpr: Annotated[
            str, typer.Argument(help="key expression, e.g. 'weaksight/cam/*/semantic' or 'weaksight/**'")
        ],
        hz: Annotated[bool, typer.Option("--hz", help="show rates and sizes instead of messages")] = False,
        count: Annotated[int | None, typer.Option("--count", "-n", help="stop after N samples")] = None,
        duration: Annotated[float | None, typer.Option("--duration", help="stop after S seconds")] = None,
        as_json: Annotated[bool, typer.Option("--json", help="one JSON summary per sample")] = False,
        window: Annotated[float, typer.Option("--window", help="rate window in seconds (--hz)")] = 5.0,
        *,
        bus_flags: BusFlags,
    ) -> None:
        """Print a readable summary of any stream (like `ros2 topic echo` / `ros2 topic hz`)."""
        if count is not None and count <= 0:
            raise typer.BadParameter(f"{count} must be positive", param_hint="--count")
        if not math.isfinite(window) or window <= 0:
            raise typer.BadParameter(f"{window} must be a positive number of seconds", param_hint="--window")
        bus = bus_flags.open()
        try:
            tap_stream(bus, keyexpr, count=count, hz=hz, duration=duration, span=window, as_json=as_json)
        except KeyboardInterrupt:
            pass
        except bus._z.ZError as e:  # e.g. a malformed key expression
            err_console.print(f"[red]tap {keyexpr!r}: {str(e).split(' at ')[0]}[/red]")
            raise typer.Exit(2) from None
        finally:
            bus.close()
