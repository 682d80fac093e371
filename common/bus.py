"""The bus: a thin, typed wrapper over Zenoh sessions, and an in-memory twin for tests.

Two delivery semantics, chosen per stream (docs/PROTOCOL.md lists which stream uses which):

* ``Delivery.LATEST``  - frames and other live streams. The publisher uses DROP congestion control, the
  subscriber keeps only the newest ``depth`` samples. Every loss is counted: samples we overwrite locally
  (``dropped``) and samples that never arrived, found from gaps in the per-publisher sequence number that
  every put carries in its attachment (``lost``).
* ``Delivery.RELIABLE`` - proposals the labeler stores, labels, jobs. The publisher uses BLOCK congestion
  control; the subscriber keeps ``depth`` samples in memory and the rest in a bounded disk spill, in order
  (common/inbox.py), so a slow consumer never blocks Zenoh's receive threads (which would stall every other
  key and query of the link); a sample refused at the spill's byte limit is counted (``overflow``).
* ``Delivery.NEWEST`` - a subscriber-side choice for state streams (model announcements, status): the
  publisher is reliable, the subscriber keeps the newest sample per key (replaced ones counted
  ``coalesced``).

Where a sender must *know* that a message was taken (ingest into the store, a label, a job claim), it sends a
request (`Bus.request`) and the receiver replies with an `Ack` after the fact is durable.

No zenoh call is made inside a zenoh callback and no callback waits: callbacks only append to our own
queues (common/inbox.py); decoding, handlers and replies run in our threads. A queryable's callback hands
the query to its worker through a bounded queue; queries past the bound are answered "busy" by the worker
(counted), so a flood of queries on one key neither blocks Zenoh nor delays other keys.

Longer than 500 lines on purpose: the interface, the Zenoh bus and its in-memory twin share the inbox,
attachment, parameter and reply code, and one file keeps the twin's behaviour next to what it imitates.
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, Field, field_validator

from common.codec import Codec, CodecError, encoding_for
from common.inbox import FifoInbox, Inbox, LatestInbox, NewestInbox, pack_attachment, unpack_attachment
from common.keys import Keys
from common.limits import ReasonCounter, reason_of
from common.messages import Message

log = logging.getLogger("weaksight.bus")
_pack_attachment, _unpack_attachment = pack_attachment, unpack_attachment  # the names recorder/replay/tap use
M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)


class Delivery(StrEnum):
    LATEST = "latest"
    RELIABLE = "reliable"
    NEWEST = "newest"  # subscribers only: newest sample per key (publishers of such streams are reliable)


class BusConfig(BaseModel):
    """How a service joins the Zenoh network. TLS and user/password authentication go in `zenoh_config`."""

    model_config = {"extra": "forbid"}
    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=list, description="endpoints, e.g. tcp/10.0.0.2:7447")
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = True
    prefix: str = "weaksight"
    shared_memory: bool = True
    zenoh_config: Path | None = Field(None, description="a Zenoh JSON5 config file applied first")
    color_codec: Literal["raw", "png", "jpeg"] = "raw"
    depth_codec: Literal["raw", "png"] = "raw"
    jpeg_quality: int = Field(90, ge=1, le=100)
    query_timeout_s: float = Field(10.0, gt=0)
    spill_dir: Path | None = Field(None, description="where full reliable inboxes spill (None: the temp dir)")
    spill_max_mb: float = Field(256.0, gt=0, description="disk a reliable inbox may spill, MiB")
    query_depth: int = Field(256, ge=1, description="queries waiting per queryable; more are answered busy")

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for ep in v:
            if "/" not in ep:
                raise ValueError(f"endpoint {ep!r} must look like tcp/HOST:PORT (or tls/, udp/, quic/)")
        return v

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        Keys(v)
        return v

    def codec(self) -> Codec:
        return Codec(self.color_codec, self.depth_codec, self.jpeg_quality)


@dataclass
class StreamStats:
    received: int = 0
    dropped: int = 0  # overwritten in our keep-latest slot
    lost: int = 0  # sequence gaps: never reached us
    spilled: int = 0  # reliable samples that waited on disk (not lost)
    overflow: int = 0  # reliable samples refused: memory and spill full (lost, counted)
    coalesced: int = 0  # newest-per-key samples replaced by a newer one of the same key (by design)
    decode_errors: int = 0
    last_error: str = ""
    sent: int = 0
    bytes: int = 0
    seq_jumps: int = 0  # implausible sequence jumps in a sender's attachment: not believed, not `lost`
    reasons: ReasonCounter = field(default_factory=ReasonCounter)  # decode_errors by field

    def as_dict(self) -> dict[str, Any]:
        return {k: (v.counts if isinstance(v, ReasonCounter) else v) for k, v in self.__dict__.items()}


@dataclass
class Envelope(Generic[M]):
    msg: M
    key: str
    publisher: str = ""
    seq: int = -1
    sent_at: float = 0.0
    received_at: float = field(default_factory=time.time)
    size: int = 0


class Subscription(Generic[M]):
    """Typed receiving end. `recv` returns the next valid message; bad ones are counted, logged and skipped."""

    def __init__(self, key: str, cls: type[M], inbox: Inbox, codec: Codec, closer: Callable[[], None]):
        self.key, self.cls, self._inbox, self._codec, self._closer = key, cls, inbox, codec, closer
        self.stats = inbox.stats

    def recv_envelope(self, timeout: float | None = None) -> Envelope[M] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self._inbox.pop(left)
            if item is None:
                return None
            key, payload, att = item
            if not isinstance(payload, bytes):
                payload = payload.to_bytes()  # a lazily held Zenoh buffer (keep-newest): the one copy, here
            pid, seq, sent = unpack_attachment(att)
            try:
                msg = self._codec.decode(payload, self.cls)
            except CodecError as e:
                self.stats.decode_errors += 1
                self.stats.reasons.add(reason_of(str(e)))
                self.stats.last_error = f"{key}: {e}"
                log.warning("dropping a bad message on %s: %s", key, e)
                continue
            self.stats.received += 1
            return Envelope(msg, key, pid, seq, sent, time.time(), len(payload))

    def recv(self, timeout: float | None = None) -> M | None:
        env = self.recv_envelope(timeout)
        return None if env is None else env.msg

    def pending(self) -> int:
        with self._inbox.cond:
            return self._inbox.pending()

    def take(self, n: int) -> list[M]:
        """Up to `n` messages already waiting, without waiting (bad ones counted and skipped)."""
        out: list[M] = []
        while len(out) < n:
            msg = self.recv(0.0)
            if msg is None:
                break
            out.append(msg)
        return out

    def add_waker(self, ev: threading.Event) -> None:
        """`ev` is set on every arrival (and on close): a `FairScheduler` waits on one event for many inputs."""
        with self._inbox.cond:
            self._inbox.wakers.append(ev)
            if self._inbox.pending():
                ev.set()

    def remove_waker(self, ev: threading.Event) -> None:
        with self._inbox.cond:
            if ev in self._inbox.wakers:
                self._inbox.wakers.remove(ev)

    def __iter__(self) -> Iterator[M]:
        while not self._inbox.closed:
            msg = self.recv(0.2)
            if msg is not None:
                yield msg

    def close(self) -> None:
        self._inbox.close()
        self._closer()


class Publisher(Generic[M]):
    def __init__(self, key: str, cls: type[M], codec: Codec, send: Callable[[bytes, bytes], None], pid: str):
        self.key, self.cls, self._codec, self._send, self._pid = key, cls, codec, send, pid
        self._seq = itertools.count()
        self.stats = StreamStats()
        self._lock = threading.Lock()

    def encode(self, msg: M) -> bytes:
        if not isinstance(msg, self.cls):
            raise TypeError(f"{self.key}: expected {self.cls.kind}, got {type(msg).__name__}")
        return self._codec.encode(msg)

    def put(self, msg: M) -> int:
        return self.put_payload(self.encode(msg))

    def put_payload(self, payload: bytes) -> int:
        """Publish an already encoded message (one `encode` serves an outbox and the wire)."""
        with self._lock:  # sequence numbers must reach the wire in order
            att = pack_attachment(self._pid, next(self._seq))
            self._send(payload, att)
        self.stats.sent += 1
        self.stats.bytes += len(payload)
        return len(payload)


@dataclass
class Request:
    """What a served handler sees: the decoded request message (or None), the key and selector parameters."""

    key: str
    params: dict[str, str]
    msg: Message | None
    payload: bytes


Reply = Message | bytes | list[Message | bytes] | None


class Bus(ABC):
    """The interface every node talks to; `ZenohBus` for real, `MemoryBus` in tests."""

    def __init__(self, config: BusConfig | None = None):
        self.config = config or BusConfig()
        self.keys = Keys(self.config.prefix)
        self.codec = self.config.codec()
        self.id = uuid.uuid4().hex[:12]
        self.queries_refused: dict[str, int] = {}  # per served key: queries answered "busy"

    @abstractmethod
    def publisher(self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE) -> Publisher[M]: ...

    def inbox(self, delivery: Delivery, depth: int) -> Inbox:
        """The receiving queue of one subscription (the same for Zenoh and in memory): never waits on push."""
        stats, delivery = StreamStats(), Delivery(delivery)
        if delivery is Delivery.LATEST:
            return LatestInbox(depth, stats)
        if delivery is Delivery.NEWEST:
            return NewestInbox(depth, stats)
        return FifoInbox(depth, stats, self.config.spill_dir, int(self.config.spill_max_mb * 2**20))

    @abstractmethod
    def subscribe(
        self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE, depth: int = 64
    ) -> Subscription[M]: ...

    @abstractmethod
    def serve(
        self, key: str, handler: Callable[[Request], Reply], request_type: type[Message] | None = None
    ) -> Callable[[], None]:
        """Answer queries on `key` from a worker thread; returns a function that stops serving."""

    @abstractmethod
    def request_raw(
        self, selector: str, payload: bytes | None, timeout: float | None
    ) -> list[tuple[str, bytes | None, str]]:
        """Send a query; returns (key, payload, error) per reply, in arrival order."""

    @abstractmethod
    def token(self, key: str) -> Callable[[], None]:
        """Declare a liveliness token; returns a function that withdraws it."""

    @abstractmethod
    def alive(self, key: str, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens matching `key`."""

    @abstractmethod
    def close(self) -> None: ...

    def request(
        self,
        selector: str,
        msg: Message | None,
        reply_type: type[R],
        timeout: float | None = None,
    ) -> list[R]:
        """A query with a typed request and typed replies. Error replies raise `BusError`."""
        payload = self.codec.encode(msg) if msg is not None else None
        out: list[R] = []
        for key, data, err in self.request_raw(selector, payload, timeout):
            if err:
                raise BusError(f"{key}: {err}")
            out.append(self.codec.decode(data, reply_type))
        return out

    def request_one(
        self, selector: str, msg: Message | None, reply_type: type[R], timeout: float | None = None
    ) -> R:
        replies = self.request(selector, msg, reply_type, timeout)
        if not replies:
            raise BusError(f"{selector}: no reply (is the service running and reachable?)")
        return replies[0]

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class BusError(RuntimeError):
    pass


def _decode_request(codec: Codec, payload: bytes, request_type: type[Message] | None) -> Message | None:
    if not payload or request_type is None:
        return None
    return codec.decode(payload, request_type)


def _encode_replies(codec: Codec, reply: Reply) -> list[bytes]:
    items = reply if isinstance(reply, list) else ([] if reply is None else [reply])
    return [x if isinstance(x, bytes | bytearray) else codec.encode(x) for x in items]


def _parse_params(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for part in filter(None, text.split(";")):
        k, _, v = part.partition("=")
        out[k] = v
    return out


# ------------------------------------------------------------------------------------------------
# Zenoh
# ------------------------------------------------------------------------------------------------


def zenoh_config(cfg: BusConfig) -> Any:
    import zenoh

    zc = zenoh.Config.from_file(str(cfg.zenoh_config)) if cfg.zenoh_config else zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    return zc


class ZenohBus(Bus):
    def __init__(self, config: BusConfig | None = None):
        super().__init__(config)
        import zenoh

        self._z = zenoh
        try:
            self.session = zenoh.open(zenoh_config(self.config))
        except zenoh.ZError as e:
            raise BusError(
                f"bus: could not open a zenoh session ({e}); check bus.connect/listen/zenoh_config"
            ) from e
        self._decls: list[Any] = []
        self._stops: list[Callable[[], None]] = []
        self._closed = False

    def publisher(self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE) -> Publisher[M]:
        z = self._z
        latest = Delivery(delivery) is Delivery.LATEST
        cc = z.CongestionControl.DROP if latest else z.CongestionControl.BLOCK
        zpub = self.session.declare_publisher(
            key, encoding=encoding_for(cls), congestion_control=cc, reliability=z.Reliability.RELIABLE
        )
        self._decls.append(zpub)

        def send(payload: bytes, att: bytes) -> None:
            zpub.put(payload, attachment=att)

        pub = Publisher(key, cls, self.codec, send, self.id)
        pub.matching = lambda: bool(zpub.matching_status.matching)  # type: ignore[attr-defined]
        return pub

    def subscribe(
        self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE, depth: int = 64
    ) -> Subscription[M]:
        inbox = self.inbox(delivery, depth)
        # keep-newest streams hold Zenoh's own buffer (ZBytes) and copy it out only when the consumer takes
        # it: most frames of a fast camera are overwritten unread, and each to_bytes() of a 540x960 frame is
        # ~0.5 ms of a core (measured). Holding a shared-memory buffer is safe: when the pool is short the
        # sender falls back to the socket (checked with zenoh 1.10), it never waits. Reliable samples are
        # all read anyway, and a FIFO may hold many: they are copied at once, freeing the buffer.
        lazy = Delivery(delivery) is not Delivery.RELIABLE

        def on_sample(sample: Any) -> None:  # zenoh thread: hand over and return, no zenoh calls
            att = sample.attachment
            payload = sample.payload if lazy else sample.payload.to_bytes()
            inbox.push((str(sample.key_expr), payload, att.to_bytes() if att else None))

        zsub = self.session.declare_subscriber(key, on_sample)
        self._decls.append(zsub)

        def closer() -> None:
            try:
                zsub.undeclare()
            except Exception:
                pass

        return Subscription(key, cls, inbox, self.codec, closer)

    def serve(
        self, key: str, handler: Callable[[Request], Reply], request_type: type[Message] | None = None
    ) -> Callable[[], None]:
        waiting: deque[Any] = deque()  # queries for the worker, at most `query_depth`
        refused: deque[Any] = deque()  # past the bound: the worker answers them "busy"
        cond = threading.Condition()
        stop = threading.Event()
        depth = self.config.query_depth

        def on_query(query: Any) -> None:  # zenoh thread: hand over and return, never wait, no zenoh calls
            with cond:
                (waiting if len(waiting) < depth else refused).append(query)
                cond.notify()

        q = self.session.declare_queryable(key, on_query)
        self._decls.append(q)

        def worker() -> None:
            while True:
                with cond:
                    while not waiting and not refused and not stop.is_set():
                        cond.wait(0.5)
                    if stop.is_set():
                        return
                    busy = list(refused)
                    refused.clear()
                    query = waiting.popleft() if waiting else None
                for b in busy:
                    self.queries_refused[key] = self.queries_refused.get(key, 0) + 1
                    try:
                        b.reply_err(f"busy: more than {depth} queries waiting on {key}; retry later")
                        b.drop()
                    except Exception:
                        pass
                if query is None:
                    continue
                try:
                    payload = query.payload.to_bytes() if query.payload is not None else b""
                    req = Request(str(query.key_expr), _parse_params(str(query.parameters)), None, payload)
                    req.msg = _decode_request(self.codec, payload, request_type)
                    reply_key = key if not any(c in key for c in "*$") else str(query.key_expr)
                    for data in _encode_replies(self.codec, handler(req)):
                        query.reply(reply_key, bytes(data))
                except Exception as e:  # one bad request never stops the server
                    log.warning("query on %s failed: %s", key, e)
                    try:
                        query.reply_err(f"{type(e).__name__}: {e}")
                    except Exception:
                        pass
                finally:
                    try:
                        query.drop()
                    except Exception:
                        pass

        t = threading.Thread(target=worker, name=f"serve:{key}", daemon=True)
        t.start()

        def stopper() -> None:
            stop.set()
            try:
                q.undeclare()
            except Exception:
                pass
            with cond:
                cond.notify_all()
            # let the worker leave recv() before the interpreter can finalise: a daemon thread still inside
            # zenoh at exit is torn down mid-Rust-frame and the process aborts ("FATAL: exception not rethrown")
            if t is not threading.current_thread():
                t.join(timeout=2.0)

        self._stops.append(stopper)
        return stopper

    def request_raw(
        self, selector: str, payload: bytes | None, timeout: float | None
    ) -> list[tuple[str, bytes | None, str]]:
        z = self._z
        replies = self.session.get(
            selector,
            payload=payload,
            timeout=timeout or self.config.query_timeout_s,
            consolidation=z.ConsolidationMode.NONE,
        )
        out = []
        for r in replies:
            if r.ok is not None:
                out.append((str(r.ok.key_expr), r.ok.payload.to_bytes(), ""))
            else:
                out.append((selector, None, r.err.payload.to_bytes().decode(errors="replace")))
        return out

    def token(self, key: str) -> Callable[[], None]:
        tok = self.session.liveliness().declare_token(key)
        self._decls.append(tok)
        return lambda: tok.undeclare()

    def alive(self, key: str, timeout: float = 1.0) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout) if r.ok)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for s in self._stops:
            s()
        try:
            self.session.close()
        except Exception:
            pass


# ------------------------------------------------------------------------------------------------
# In memory
# ------------------------------------------------------------------------------------------------


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style key expression match for the in-memory bus: '*' one chunk, '**' any number of chunks."""
    p, k = pattern.split("/"), key.split("/")

    def m(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(m(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or p[i] == k[j] or k[j] == "*") and m(i + 1, j + 1)

    return m(0, 0)


class MemoryNetwork:
    """A shared in-process 'network' several MemoryBus instances attach to (like dora's MockNode)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subs: list[tuple[str, Inbox]] = []
        self.servers: list[tuple[str, Callable[[str, bytes], list[tuple[str, bytes | None, str]]]]] = []
        self.tokens: set[str] = set()


class MemoryBus(Bus):
    """Same API as ZenohBus, in one process, through the same codec (so serialisation is exercised)."""

    def __init__(self, config: BusConfig | None = None, network: MemoryNetwork | None = None):
        super().__init__(config)
        self.network = network or MemoryNetwork()
        self._mine: list[Any] = []

    def publisher(self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE) -> Publisher[M]:
        def send(payload: bytes, att: bytes) -> None:
            with self.network.lock:
                targets = [ib for pat, ib in self.network.subs if key_matches(pat, key)]
            for ib in targets:
                ib.push((key, payload, att))

        return Publisher(key, cls, self.codec, send, self.id)

    def subscribe(
        self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE, depth: int = 64
    ) -> Subscription[M]:
        inbox = self.inbox(delivery, depth)
        entry = (key, inbox)
        with self.network.lock:
            self.network.subs.append(entry)
        self._mine.append(entry)

        def closer() -> None:
            with self.network.lock:
                if entry in self.network.subs:
                    self.network.subs.remove(entry)

        return Subscription(key, cls, inbox, self.codec, closer)

    def serve(
        self, key: str, handler: Callable[[Request], Reply], request_type: type[Message] | None = None
    ) -> Callable[[], None]:
        def answer(qkey: str, payload: bytes) -> list[tuple[str, bytes | None, str]]:
            sel, _, params = qkey.partition("?")
            try:
                req = Request(sel, _parse_params(params), None, payload or b"")
                req.msg = _decode_request(self.codec, payload or b"", request_type)
                return [(key, bytes(d), "") for d in _encode_replies(self.codec, handler(req))]
            except Exception as e:
                return [(key, None, f"{type(e).__name__}: {e}")]

        entry = (key, answer)
        with self.network.lock:
            self.network.servers.append(entry)
        self._mine.append(entry)

        def stop() -> None:
            with self.network.lock:
                if entry in self.network.servers:
                    self.network.servers.remove(entry)

        return stop

    def request_raw(
        self, selector: str, payload: bytes | None, timeout: float | None
    ) -> list[tuple[str, bytes | None, str]]:
        sel = selector.partition("?")[0]
        with self.network.lock:
            servers = [
                fn for pat, fn in self.network.servers if key_matches(pat, sel) or key_matches(sel, pat)
            ]
        out: list[tuple[str, bytes | None, str]] = []
        for fn in servers:
            out.extend(fn(selector, payload or b""))
        return out

    def token(self, key: str) -> Callable[[], None]:
        with self.network.lock:
            self.network.tokens.add(key)
        self._mine.append(key)
        return lambda: self.network.tokens.discard(key)

    def alive(self, key: str, timeout: float = 1.0) -> list[str]:
        with self.network.lock:
            return sorted(t for t in self.network.tokens if key_matches(key, t))

    def close(self) -> None:
        with self.network.lock:
            for e in self._mine:
                if isinstance(e, str):
                    self.network.tokens.discard(e)
                elif e in self.network.subs:
                    self.network.subs.remove(e)
                    e[1].close()
                elif e in self.network.servers:
                    self.network.servers.remove(e)
        self._mine.clear()


def open_bus(config: BusConfig | None = None, memory: MemoryNetwork | None = None) -> Bus:
    """A ZenohBus, or a MemoryBus attached to `memory` when given (tests, single-process runs)."""
    if memory is not None:
        return MemoryBus(config, memory)
    return ZenohBus(config)
