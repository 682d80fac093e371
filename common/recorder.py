"""The recording engine behind `weaksight record` (file format and reader: common/recording.py).

Threads: Zenoh's receive threads only copy the sample into a bounded queue and return (never blocked: when
the queue is full the sample is dropped and counted as a recorder drop); one writer thread (the caller of
`Recorder.run`) writes MCAP; a status thread queries every service's status queryable now and then (its
replies become ``status/<service>/<instance>`` channels, and each service's config a metadata record).
It lives below the services so a benchmark or a tool can record without the application package.
Longer than 500 lines because the queue, the file writer and the recorder share one threading contract.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import Bus, MemoryBus, ZenohBus, _unpack_attachment, key_matches
from common.codec import encoding_for
from common.config import ServiceConfig
from common.messages import MESSAGE_TYPES, SCHEMA_VERSION, ServiceStatus
from common.recording import (
    MESSAGE_ENCODING,
    META_RUN,
    META_SERVICE,
    META_SUMMARY,
    PROFILE,
    SCHEMA_ENCODING,
    SCHEMA_PREFIX,
    kind_of,
    message_schema,
    parse_encoding,
)
from common.service import Service

log = logging.getLogger("weaksight.record")

DEFAULT_CHUNK_BYTES = 256 * 1024  # small chunks: a SIGKILL loses at most the chunk being filled
DEFAULT_FLUSH_S = 1.0  # and a slow stream's open chunk is written out at least this often
DEFAULT_QUEUE_BYTES = 512 * 1024 * 1024  # ~200 raw 540x960 frames of slack while the disk stalls
DEFAULT_STATUS_S = 2.0
COMPRESSIONS = ("none", "lz4", "zstd")
# raw frames at 10 fps are 26 MB/s: chunk compression is what costs CPU (bench record: none ~7%, lz4 ~18%
# of a core, zstd could not keep up on the loaded 2-core machine); compress offline or choose it per run
DEFAULT_COMPRESSION = "none"


def weaksight_version() -> str:
    try:
        from importlib.metadata import version

        return version("weaksight")
    except Exception:  # noqa: BLE001 - running from a source tree that was never installed
        return "unknown"


def default_keys(prefix: str, camera: str) -> list[str]:
    """Every stream of one camera ('*': of every camera)."""
    return [
        f"{prefix}/cam/{camera}/frame",
        f"{prefix}/cam/{camera}/proposals",
        f"{prefix}/cam/{camera}/semantic",
    ]


# ------------------------------------------------------------------------------------------------
# raw subscriptions: exact payload + encoding + attachment, in zenoh's thread, no zenoh calls
# ------------------------------------------------------------------------------------------------

RawCallback = Callable[[str, bytes, str, bytes | None], None]


def subscribe_raw(bus: Bus, keyexpr: str, cb: RawCallback) -> Callable[[], None]:
    """Call `cb(key, payload, encoding, attachment)` for every sample on `keyexpr`; returns the undeclarer."""
    if isinstance(bus, ZenohBus):

        def on_sample(sample: Any) -> None:  # zenoh thread: copy out and return
            att = sample.attachment
            cb(
                str(sample.key_expr),
                sample.payload.to_bytes(),
                str(sample.encoding),
                att.to_bytes() if att else None,
            )

        sub = bus.session.declare_subscriber(keyexpr, on_sample)

        def undeclare() -> None:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - session already closed
                pass

        return undeclare
    if isinstance(bus, MemoryBus):  # in-memory twin: derive the encoding from the payload's kind

        class _Tap:
            def push(self, item: tuple[str, bytes, bytes | None]) -> None:
                key, payload, att = item
                kind = kind_of(payload)
                cls = MESSAGE_TYPES.get(kind or "")
                cb(key, bytes(payload), encoding_for(cls) if cls else "", att)

            def close(self) -> None:
                pass

        entry = (keyexpr, _Tap())
        with bus.network.lock:
            bus.network.subs.append(entry)

        def remove() -> None:
            with bus.network.lock:
                if entry in bus.network.subs:
                    bus.network.subs.remove(entry)

        return remove
    raise TypeError(f"record: unsupported bus {type(bus).__name__}")


# ------------------------------------------------------------------------------------------------
# statistics
# ------------------------------------------------------------------------------------------------


@dataclass
class ChannelStats:
    kind: str = ""
    messages: int = 0
    bytes: int = 0
    drops: int = 0  # dropped by the recorder (queue full): must stay 0
    lost: int = 0  # never reached the recorder: gaps in the publishers' sequence numbers
    last_seq: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "messages": self.messages,
            "bytes": self.bytes,
            "drops": self.drops,
            "lost": self.lost,
        }


class _Queue:
    """Bounded by bytes; `push` never blocks (zenoh's thread), a full queue drops and counts."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.items: deque = deque()
        self.nbytes = 0
        self.cond = threading.Condition()
        self.high_water = 0

    def push(self, item: tuple, size: int) -> bool:
        with self.cond:
            if self.nbytes + size > self.max_bytes and self.items:
                return False
            self.items.append(item)
            self.nbytes += size
            self.high_water = max(self.high_water, self.nbytes)
            self.cond.notify()
            return True

    def pop(self, timeout: float) -> tuple | None:
        with self.cond:
            if not self.items:
                self.cond.wait(timeout)
            if not self.items:
                return None
            item = self.items.popleft()
            self.nbytes -= len(item[1])
            return item


# ------------------------------------------------------------------------------------------------
# one MCAP file
# ------------------------------------------------------------------------------------------------


class _McapFile:
    def __init__(self, path: Path, compression: str, chunk_bytes: int, run_meta: dict[str, str]):
        from mcap.writer import CompressionType, Writer

        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        # written under a side name and renamed once the header is on disk: a reader that finds `path`
        # (a viewer tailing the recording, a test) never sees an empty file without the MCAP magic
        partial = path.with_name(path.name + ".part")
        self.stream = partial.open("wb")
        comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[
            compression
        ]
        self.writer = Writer(self.stream, chunk_size=chunk_bytes, compression=comp)
        self.writer.start(profile=PROFILE, library=f"weaksight {weaksight_version()}")
        self.writer.add_metadata(META_RUN, run_meta)
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.stats: dict[str, ChannelStats] = {}
        self.services: set[str] = set()
        self.opened = time.monotonic()
        self.first_ns = 0
        self.stream.flush()
        os.replace(partial, path)

    def size(self) -> int:
        return self.stream.tell()

    def schema_id(self, kind: str | None, schema: tuple[str, str, bytes] | None = None) -> int:
        name = schema[0] if schema else f"{SCHEMA_PREFIX}{kind}"
        sid = self.schemas.get(name)
        if sid is None:
            if schema is not None:
                sid = self.writer.register_schema(name, schema[1], schema[2])
            elif kind in MESSAGE_TYPES:
                data = json.dumps(message_schema(MESSAGE_TYPES[kind])).encode()
                sid = self.writer.register_schema(name, SCHEMA_ENCODING, data)
            else:
                sid = 0  # no schema: an encoding we do not know
            self.schemas[name] = sid
        return sid

    def channel_id(self, topic: str, encoding: str) -> int:
        cid = self.channels.get(topic)
        if cid is None:
            parsed = parse_encoding(encoding)
            if parsed is not None:
                kind, ver = parsed
                cid = self.writer.register_channel(
                    topic,
                    MESSAGE_ENCODING,
                    self.schema_id(kind),
                    {"zenoh_encoding": encoding, "kind": kind, "schema_version": str(ver)},
                )
            else:
                cid = self.writer.register_channel(
                    topic, encoding or "application/octet-stream", 0, {"zenoh_encoding": encoding}
                )
            self.channels[topic] = cid
        return cid

    def write(self, topic: str, encoding: str, data: bytes, log_ns: int, pub_ns: int, seq: int) -> None:
        cid = self.channel_id(topic, encoding)
        self.writer.add_message(
            cid, log_time=log_ns, data=data, publish_time=pub_ns, sequence=seq & 0xFFFFFFFF
        )
        self.first_ns = self.first_ns or log_ns

    def write_derived(
        self, topic: str, schema: tuple[str, str, bytes], encoding: str, data: bytes, log_ns: int
    ) -> None:
        cid = self.channels.get(topic)
        if cid is None:
            cid = self.writer.register_channel(
                topic, encoding, self.schema_id(None, schema), {"derived": "foxglove"}
            )
            self.channels[topic] = cid
        self.writer.add_message(cid, log_time=log_ns, data=data, publish_time=log_ns)

    def close(self, summary: dict[str, Any]) -> None:
        self.writer.add_metadata(
            META_SUMMARY, {"channels": json.dumps(summary), "closed": f"{time.time():.6f}"}
        )
        self.writer.finish()
        self.stream.flush()
        os.fsync(self.stream.fileno())
        self.stream.close()


# ------------------------------------------------------------------------------------------------
# the recorder
# ------------------------------------------------------------------------------------------------


class Recorder:
    """Record `keyexprs` from `bus` into `path` (rotated into path_0000.mcap, ... when a split is set)."""

    def __init__(
        self,
        bus: Bus,
        path: str | Path,
        keyexprs: list[str],
        *,
        split_bytes: int | None = None,
        split_s: float | None = None,
        compression: str = DEFAULT_COMPRESSION,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        flush_s: float = DEFAULT_FLUSH_S,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        status_s: float | None = DEFAULT_STATUS_S,
        converter: Any = None,
    ):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression: {compression!r} is not one of {', '.join(COMPRESSIONS)}")
        if not keyexprs:
            raise ValueError("keyexprs: record at least one key expression")
        self.bus, self.path, self.keyexprs = bus, Path(path), list(keyexprs)
        self.split_bytes, self.split_s = split_bytes, split_s
        self.compression, self.chunk_bytes, self.flush_s = compression, chunk_bytes, flush_s
        self.status_s = status_s
        self.queue = _Queue(queue_bytes)
        self.stats: dict[str, ChannelStats] = {}
        self.stats_lock = threading.Lock()
        self.files: list[Path] = []
        self.file_summaries: list[dict[str, Any]] = []
        self._undeclare: list[Callable[[], None]] = []
        self._file: _McapFile | None = None
        self._stop = threading.Event()
        self._status_thread: threading.Thread | None = None
        self.started = time.time()
        # derived channels (e.g. weaksight.foxglove_export.FoxgloveConverter): convert(key, enc, payload, t)
        self.converter = converter

    # --- receive side (zenoh threads) -----------------------------------------------------------------
    def _on_sample(self, key: str, payload: bytes, encoding: str, att: bytes | None) -> None:
        t = time.time_ns()
        pid, seq, sent = _unpack_attachment(att)
        with self.stats_lock:
            st = self.stats.get(key)
            if st is None:
                parsed = parse_encoding(encoding)
                st = self.stats[key] = ChannelStats(kind=parsed[0] if parsed else encoding)
            if seq >= 0:
                last = st.last_seq.get(pid)
                if last is not None and seq > last + 1:
                    st.lost += seq - last - 1
                st.last_seq[pid] = seq
        item = (key, payload, encoding, t, int(sent * 1e9) if sent > 0 else t, max(seq, 0))
        if not self.queue.push(item, len(payload)):
            with self.stats_lock:
                st.drops += 1

    def _poll_status(self) -> None:
        """Own thread: query every status queryable; replies are recorded like samples."""
        enc = encoding_for(ServiceStatus)
        while not self._stop.wait(self.status_s or 1.0):
            try:
                replies = self.bus.request_raw(self.bus.keys.status(), None, 1.0)
            except Exception as e:  # noqa: BLE001 - the bus is closing, or nobody answers
                log.debug("status poll failed: %s", e)
                continue
            for key, data, err in replies:
                if data and not err:
                    self._on_sample(key, data, enc, None)

    def start(self) -> None:
        """Subscribe (and start polling status); samples queue up until `run` writes them."""
        for k in self.keyexprs:
            self._undeclare.append(subscribe_raw(self.bus, k, self._on_sample))
        if self.status_s:
            self._status_thread = threading.Thread(
                target=self._poll_status, name="record-status", daemon=True
            )
            self._status_thread.start()

    # --- writer side (the caller's thread) --------------------------------------------------------------
    def _next_path(self) -> Path:
        if not (self.split_bytes or self.split_s):
            return self.path
        return self.path.with_name(f"{self.path.stem}_{len(self.files):04d}{self.path.suffix or '.mcap'}")

    def _run_meta(self) -> dict[str, str]:
        return {
            "weaksight_version": weaksight_version(),
            "schema_version": str(SCHEMA_VERSION),
            "prefix": self.bus.keys.prefix,
            "keyexprs": json.dumps(self.keyexprs),
            "host": socket.gethostname(),
            "pid": str(os.getpid()),
            "started": f"{self.started:.6f}",
            "file_index": str(len(self.files)),
            "compression": self.compression,
        }

    def _open(self) -> _McapFile:
        path = self._next_path()
        meta = self._run_meta()
        self.files.append(path)
        f = _McapFile(path, self.compression, self.chunk_bytes, meta)
        log.info("recording to %s", path)
        return f

    def _close(self, f: _McapFile) -> None:
        summary = {k: v.as_dict() for k, v in f.stats.items()}
        with self.stats_lock:  # drops and losses are counted on arrival, per run: attribute them here
            for k, v in summary.items():
                if k in self.stats:
                    v["drops_total"] = self.stats[k].drops
                    v["lost_total"] = self.stats[k].lost
        f.close(summary)
        self.file_summaries.append({"path": str(f.path), "channels": summary})

    def _service_meta(self, f: _McapFile, key: str, data: bytes) -> None:
        if key in f.services:
            return
        f.services.add(key)
        try:
            st = self.bus.codec.decode(data, ServiceStatus)
        except Exception:  # noqa: BLE001 - a bad status reply is still recorded as bytes
            return
        f.writer.add_metadata(
            f"{META_SERVICE}{st.service}/{st.instance}",
            {
                "service": st.service,
                "instance": st.instance,
                "host": st.host,
                "pid": str(st.pid),
                "started": f"{st.started:.6f}",
                "config": json.dumps(st.config, default=str),
            },
        )

    def _write(self, item: tuple) -> None:
        key, payload, encoding, t, pub, seq = item
        f = self._file
        assert f is not None
        if key.startswith(f"{self.bus.keys.prefix}/status/"):
            self._service_meta(f, key, payload)
        f.write(key, encoding, payload, t, pub, seq)
        st = f.stats.get(key)
        if st is None:
            parsed = parse_encoding(encoding)
            st = f.stats[key] = ChannelStats(kind=parsed[0] if parsed else encoding)
        st.messages += 1
        st.bytes += len(payload)
        if self.converter is not None:
            try:
                for topic, schema, enc, data in self.converter.convert(key, encoding, payload, t):
                    f.write_derived(topic, schema, enc, data, t)
            except Exception as e:  # noqa: BLE001 - a bad message never stops the recording
                log.warning("foxglove channels for %s: %s", key, e)

    def _rotate_due(self, f: _McapFile) -> bool:
        if self.split_bytes and f.size() >= self.split_bytes:
            return True
        return bool(self.split_s and time.monotonic() - f.opened >= self.split_s)

    def run(
        self, stop: threading.Event | None = None, duration: float | None = None, count: int | None = None
    ) -> None:
        """Write until `stop` is set (or `duration` s / `count` messages); then drain, close, fsync."""
        stop = stop or threading.Event()
        if not self._undeclare:
            self.start()
        self._file = self._open()
        deadline = None if duration is None else time.monotonic() + duration
        last_flush = time.monotonic()
        written = 0
        try:
            while not stop.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                if count is not None and written >= count:
                    break
                item = self.queue.pop(0.1)
                if item is not None:
                    self._write(item)
                    written += 1
                now = time.monotonic()
                if now - last_flush >= self.flush_s:
                    self._file.writer.flush()  # ends the open chunk: a kill -9 now loses nothing written
                    last_flush = now
                if self._rotate_due(self._file):
                    self._close(self._file)
                    self._file = self._open()
        finally:
            for u in self._undeclare:
                u()
            self._undeclare.clear()
            self._stop.set()
            while (item := self.queue.pop(0.0)) is not None:  # what arrived before we undeclared
                self._write(item)
            self._close(self._file)
            self._file = None

    def totals(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for fs in self.file_summaries:
            for k, v in fs["channels"].items():
                o = out.setdefault(k, {"kind": v["kind"], "messages": 0, "bytes": 0})
                o["messages"] += v["messages"]
                o["bytes"] += v["bytes"]
        with self.stats_lock:
            for k, st in self.stats.items():
                o = out.setdefault(k, {"kind": st.kind, "messages": 0, "bytes": 0})
                o["drops"], o["lost"] = st.drops, st.lost
        return out

    def live_stats(self) -> dict[str, float]:
        with self.stats_lock:
            c: dict[str, float] = {
                "drops": sum(s.drops for s in self.stats.values()),
                "lost": sum(s.lost for s in self.stats.values()),
            }
        c["queue_bytes"] = self.queue.nbytes
        c["queue_high_water_bytes"] = self.queue.high_water
        c["files"] = len(self.files)
        return c


class RecorderConfig(ServiceConfig):
    pass


class RecorderService(Service):
    """The recorder as a service: visible in `weaksight status` with its drops and losses."""

    name = "recorder"

    def __init__(self, bus: Bus, config: ServiceConfig, recorder: Recorder, duration: float | None = None):
        super().__init__(bus, config)
        self.recorder, self.duration = recorder, duration

    def setup(self) -> None:
        self.recorder.start()

    def loop(self) -> None:
        self.recorder.run(self.stop_event, self.duration)

    def status(self) -> ServiceStatus:
        st = super().status()
        st.counters.update(self.recorder.live_stats())
        st.dropped = int(st.counters["drops"])
        return st


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def print_summary(rec: Recorder) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"recorded {', '.join(str(p) for p in rec.files)}")
    for c in ("channel", "kind", "messages", "MB", "drops (recorder)", "lost (upstream)"):
        t.add_column(c, justify="left" if c in ("channel", "kind") else "right")
    for k, v in sorted(rec.totals().items()):
        t.add_row(
            k,
            v["kind"],
            str(v["messages"]),
            f"{v['bytes'] / 1e6:.1f}",
            str(v.get("drops", 0)),
            str(v.get("lost", 0)),
        )
    Console(stderr=True).print(t)


def matches_any(patterns: list[str], key: str) -> bool:
    return any(key_matches(p, key) for p in patterns)
