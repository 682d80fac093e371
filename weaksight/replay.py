"""`weaksight replay FILE`: publish a recording back onto the bus, byte for byte.

    weaksight replay runs/rec.mcap                       # everything recorded, at recorded speed
    weaksight replay runs/rec.mcap --frames-only -x 0     # only the frames, as fast as the bus takes them:
                                                          # the live services recompute everything else
    weaksight replay runs/rec.mcap --speed 2 --loop 0 --start 5 --stop 20
    weaksight replay runs/rec.mcap --remap weaksight/cam/c0=weaksight/cam/desk

Payloads are the recorded bytes with their recorded encoding; every put gets a fresh attachment (this
process's publisher id and a new sequence number per key), so receivers count losses of the replay itself.
Remapping renames keys only: the camera id *inside* a frame stays what it was, so a segmenter still
publishes proposals under the frame's own camera id. Status replies recorded from queryables
(``<prefix>/status/**``) are not replayed.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer

from common.bus import Bus, MemoryBus, ZenohBus, _pack_attachment, key_matches
from common.recording import RecordedMessage, RecordingError, iter_messages, read_info
from weaksight.ops.common import BusFlags, with_bus_flags

log = logging.getLogger("weaksight.replay")
FRAMES = "**/cam/*/frame"
STATUS = "**/status/**"


@dataclass
class ReplayOptions:
    speed: float = 1.0  # 1 = recorded speed, 2 = twice as fast, 0 = as fast as possible
    select: list[str] | None = None  # key expressions to replay (None: all)
    exclude: list[str] = field(default_factory=lambda: [STATUS])
    remap: list[tuple[str, str]] = field(default_factory=list)  # key prefix -> new prefix
    loop: int = 1  # times to play the file; 0 = forever
    start_s: float | None = None  # seconds after the first message
    stop_s: float | None = None
    reliable: bool = True  # BLOCK congestion control: a slow subscriber slows the replay, nothing is lost
    wait_subscribers_s: float = 2.0

    def __post_init__(self) -> None:
        if self.speed < 0:
            raise ValueError(f"speed: {self.speed} must be >= 0 (0 = as fast as possible)")
        if self.loop < 0:
            raise ValueError(f"loop: {self.loop} must be >= 0 (0 = forever)")
        for a, b in self.remap:
            if not a or not b or "*" in a + b:
                raise ValueError(f"remap: {a!r}={b!r} must map a key prefix to another, without wildcards")


def parse_remap(items: Iterable[str]) -> list[tuple[str, str]]:
    out = []
    for it in items:
        a, sep, b = it.partition("=")
        if not sep:
            raise ValueError(f"remap: {it!r} is not FROM=TO")
        out.append((a.strip().rstrip("/"), b.strip().rstrip("/")))
    return out


def remap_key(key: str, remap: list[tuple[str, str]]) -> str:
    for a, b in remap:
        if key == a or key.startswith(a + "/"):
            return b + key[len(a) :]
    return key


class _Publishers:
    """Raw publishers, one per key: exact payload, recorded encoding, fresh attachment."""

    def __init__(self, bus: Bus, reliable: bool):
        self.bus, self.reliable = bus, reliable
        self.pubs: dict[str, tuple[Callable[[bytes, bytes], None], Any]] = {}
        self.seqs: dict[str, itertools.count] = {}

    def get(self, key: str, encoding: str) -> Callable[[bytes, bytes], None]:
        entry = self.pubs.get(key)
        if entry is None:
            if isinstance(self.bus, ZenohBus):
                z = self.bus._z
                cc = z.CongestionControl.BLOCK if self.reliable else z.CongestionControl.DROP
                zpub = self.bus.session.declare_publisher(
                    key, encoding=encoding or None, congestion_control=cc, reliability=z.Reliability.RELIABLE
                )
                self.bus._decls.append(zpub)

                def send(payload: bytes, att: bytes, zpub: Any = zpub) -> None:
                    zpub.put(payload, attachment=att)

                entry = (send, zpub)
            elif isinstance(self.bus, MemoryBus):
                net = self.bus.network

                def send(payload: bytes, att: bytes) -> None:
                    with net.lock:
                        targets = [ib for pat, ib in net.subs if key_matches(pat, key)]
                    for ib in targets:
                        ib.push((key, payload, att))

                entry = (send, None)
            else:
                raise TypeError(f"replay: unsupported bus {type(self.bus).__name__}")
            self.pubs[key] = entry
            self.seqs[key] = itertools.count()
        return entry[0]

    def put(self, key: str, encoding: str, payload: bytes) -> None:
        send = self.get(key, encoding)
        send(payload, _pack_attachment(self.bus.id, next(self.seqs[key])))

    def wait_matching(self, timeout: float) -> bool:
        """Until every declared zenoh publisher has a subscriber (or timeout); memory buses always match."""
        deadline = time.monotonic() + timeout
        zpubs = [p for _, p in self.pubs.values() if p is not None]
        while zpubs and time.monotonic() < deadline:
            if all(p.matching_status.matching for p in zpubs):
                return True
            time.sleep(0.02)
        return not zpubs


def _selected(m: RecordedMessage, opts: ReplayOptions) -> bool:
    if opts.select is not None and not any(key_matches(p, m.topic) for p in opts.select):
        return False
    if any(key_matches(p, m.topic) for p in opts.exclude):
        return False
    return m.channel_metadata.get("derived") is None  # Foxglove channels are views, not bus streams


def replay(
    bus: Bus,
    paths: list[str | Path],
    opts: ReplayOptions | None = None,
    stop: threading.Event | None = None,
    on_publish: Callable[[str, RecordedMessage], None] | None = None,
) -> dict[str, dict[str, int]]:
    """Publish the recordings in `paths` (one after another) onto `bus`; returns messages/bytes per key."""
    opts = opts or ReplayOptions()
    stop = stop or threading.Event()
    infos = [read_info(p) for p in paths]
    t_first = min((i.start_ns for i in infos if i.start_ns), default=0)
    start_ns = None if opts.start_s is None else t_first + int(opts.start_s * 1e9)
    end_ns = None if opts.stop_s is None else t_first + int(opts.stop_s * 1e9)
    pubs = _Publishers(bus, opts.reliable)
    for info in infos:  # declare up front, so subscribers can match before the first put
        for topic, meta in info.channels.items():
            fake = RecordedMessage(topic, b"", 0, 0, 0, meta.get("zenoh_encoding", ""), None, meta)
            if _selected(fake, opts):
                pubs.get(remap_key(topic, opts.remap), meta.get("zenoh_encoding", ""))
    if opts.wait_subscribers_s > 0 and not pubs.wait_matching(opts.wait_subscribers_s):
        log.warning(
            "replay: some keys have no subscriber after %.1f s; publishing anyway", opts.wait_subscribers_s
        )
    stats: dict[str, dict[str, int]] = {}
    n_loops = itertools.count() if opts.loop == 0 else range(opts.loop)
    for _ in n_loops:
        wall0, rec0 = time.monotonic(), None
        for path in paths:
            for m in iter_messages(path, start_ns=start_ns, end_ns=end_ns):
                if stop.is_set():
                    return stats
                if end_ns is not None and m.log_time > end_ns:
                    break
                if not _selected(m, opts):
                    continue
                if rec0 is None:
                    rec0 = m.log_time
                if opts.speed > 0:
                    due = wall0 + (m.log_time - rec0) / 1e9 / opts.speed
                    while (left := due - time.monotonic()) > 0:
                        if stop.wait(min(left, 0.2)):
                            return stats
                key = remap_key(m.topic, opts.remap)
                pubs.put(key, m.encoding, m.data)
                s = stats.setdefault(key, {"messages": 0, "bytes": 0})
                s["messages"] += 1
                s["bytes"] += len(m.data)
                if on_publish is not None:
                    on_publish(key, m)
    return stats


def register(app: typer.Typer) -> None:
    @app.command("replay")
    @with_bus_flags
    def replay_cmd(
        files: Annotated[list[Path], typer.Argument(help="MCAP recordings (played one after another)")],
        speed: Annotated[
            float, typer.Option("--speed", "-x", help="1 = recorded speed, 0 = as fast as possible")
        ] = 1.0,
        frames_only: Annotated[
            bool,
            typer.Option("--frames-only", help="replay only the frames: live services recompute the rest"),
        ] = False,
        select: Annotated[
            list[str] | None, typer.Option("--select", help="replay only keys matching this")
        ] = None,
        remap: Annotated[
            list[str] | None, typer.Option("--remap", help="FROM=TO key prefix (repeatable)")
        ] = None,
        loop: Annotated[int, typer.Option("--loop", help="times to play; 0 = forever")] = 1,
        start: Annotated[float | None, typer.Option("--start", help="seconds into the recording")] = None,
        stop: Annotated[float | None, typer.Option("--stop", help="seconds into the recording")] = None,
        lossy: Annotated[
            bool, typer.Option("--lossy", help="DROP congestion control instead of BLOCK")
        ] = False,
        *,
        bus_flags: BusFlags,
    ) -> None:
        """Publish a recording back onto the bus (recorded speed, a factor, or as fast as possible)."""
        from rich.console import Console

        err = Console(stderr=True)
        sel = list(select or [])
        if frames_only:
            sel.append(FRAMES)
        try:
            opts = ReplayOptions(
                speed=speed,
                select=sel or None,
                remap=parse_remap(remap or []),
                loop=loop,
                start_s=start,
                stop_s=stop,
                reliable=not lossy,
            )
            for f in files:
                read_info(f)
        except (ValueError, RecordingError) as e:
            err.print(f"[red]replay: {e}[/red]")
            raise typer.Exit(2) from None
        bus = bus_flags.open()
        ev = threading.Event()
        import signal

        signal.signal(signal.SIGTERM, lambda *_: ev.set())
        try:
            stats = replay(bus, list(files), opts, ev)
        except KeyboardInterrupt:
            stats = {}
        finally:
            bus.close()
        for k, s in sorted(stats.items()):
            err.print(f"{k}: {s['messages']} messages, {s['bytes'] / 1e6:.1f} MB")
