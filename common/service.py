"""The Service base class every node builds on (in the spirit of a dora-rs node).

A node states its name, config class and ports (common/dataflow.py) at the top, opens them in `setup()`,
and its loop is a few lines::

    class SegmenterNode(Service):
        name = "segmenter"
        config_class = SegmenterNodeConfig
        ports = (
            Input("frame", Frame, Delivery.LATEST, camera=cfg("camera")),
            Output("proposals", ProposalSet, Delivery.RELIABLE, camera=cfg("camera")),
        )

        def setup(self) -> None:
            self.frames = self.input(self.keys.frame(self.config.camera), Frame, Delivery.LATEST, depth=1)
            self.out = self.output(self.keys.proposals(self.config.camera), ProposalSet)

        def loop(self) -> None:
            for frame in self.receive(self.frames):
                with self.handling(frame):
                    self.out.put(self.core.process(frame))

The base class gives every service a liveliness token (``<prefix>/alive/<name>/<instance>``), a status
queryable (``<prefix>/status/<name>/<instance>``), counters, and a graceful stop on SIGINT/SIGTERM.
One bad message never kills a service: `handling` logs it, counts it and moves on.

Construction and bus ownership, the same for every node: ``Node(bus, config, **injected_parts)`` never opens
or closes a bus (tests hand it a MemoryBus); ``Node.from_config(config)`` opens one from ``config.bus`` for a
process of its own, and whoever called `from_config` closes ``node.bus`` after the run
(`common.cli.run_node` does, for ``weaksight <service> run``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, ClassVar, TypeVar

from common.bus import Bus, Delivery, Publisher, Request, Subscription, open_bus
from common.codec import CodecError
from common.config import ServiceConfig
from common.dataflow import INSTANCE, NAME, Port, Serves, Token
from common.inbox import FairScheduler
from common.limits import ReasonCounter, reason_of
from common.messages import Message, ServiceStatus

M = TypeVar("M", bound=Message)


def lower_thread_priority(by: int) -> bool:
    """Raise the calling thread's nice value by `by` (Linux: nice is per thread, and threads it starts
    inherit it), so that its work takes only the CPU that normal-priority threads leave. For background work
    beside a live stream (the labeler's feature recomputes). Returns False where the OS cannot do it."""
    if by <= 0:
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + by))
    except (AttributeError, OSError):  # not Linux, or not allowed
        return False
    return True


def default_instance() -> str:
    return f"{socket.gethostname().split('.')[0]}-{os.getpid()}".replace("_", "-")


S = TypeVar("S", bound="Service")


class Service:
    name: ClassVar[str] = "service"
    config_class: ClassVar[type[ServiceConfig]] = ServiceConfig
    ports: ClassVar[tuple[Port, ...]] = ()  # the node's own streams and queries (common/dataflow.py)
    # what every service has, from this base class
    common_ports: ClassVar[tuple[Port, ...]] = (
        Serves("status", None, ServiceStatus, service=NAME, instance=INSTANCE, doc="`weaksight status`"),
        Token("alive", service=NAME, instance=INSTANCE),
    )

    def __init__(self, bus: Bus, config: ServiceConfig):
        self.bus, self.config, self.keys = bus, config, bus.keys
        self.instance = config.instance or default_instance()
        self.log = logging.getLogger(f"weaksight.{self.name}")
        self.stop_event = threading.Event()
        self.started = time.time()
        self.state = "starting"
        self.inputs: list[Subscription] = []
        self.outputs: list[Publisher] = []
        self.errors = 0
        self.skipped = 0
        self.last_error = ""
        self.counters: dict[str, float] = {}
        self.rejected = ReasonCounter()  # requests refused as malformed or out of bounds, by reason
        self.rejected_by_key: dict[str, int] = {}
        self._cleanup: list[Callable[[], None]] = []

    @classmethod
    def from_config(cls: type[S], config: Any) -> S:
        """The node on a bus of its own, opened from ``config.bus``; the caller closes ``node.bus``."""
        return cls(open_bus(config.bus), config)

    # --- declared by subclasses ---------------------------------------------------------------
    def setup(self) -> None:
        """Declare inputs/outputs and build the core."""

    def loop(self) -> None:
        """The service's main loop; return when `self.running` turns false."""
        self.stop_event.wait()

    def teardown(self) -> None:
        """Release what setup took (files, threads)."""

    # --- building blocks ----------------------------------------------------------------------
    def input(
        self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE, depth: int = 64
    ) -> Subscription[M]:
        sub = self.bus.subscribe(key, cls, delivery, depth)
        self.inputs.append(sub)
        return sub

    def output(self, key: str, cls: type[M], delivery: Delivery = Delivery.RELIABLE) -> Publisher[M]:
        pub = self.bus.publisher(key, cls, delivery)
        self.outputs.append(pub)
        return pub

    def serve(
        self, key: str, handler: Callable[[Request], Any], request_type: type[Message] | None = None
    ) -> None:
        def guarded(req: Request) -> Any:
            try:
                if request_type is not None and req.payload:  # decoded here, so a refusal is counted
                    req.msg = self.bus.codec.decode(req.payload, request_type)
                reply = handler(req)
            except CodecError as e:
                self.reject(key, str(e))
                raise
            except Exception as e:
                self.record_error(f"{key}: {e}")
                raise
            refusal = getattr(reply, "error", "") or ("" if getattr(reply, "ok", True) else reply.detail)
            if refusal:  # a typed protocol's or an Ack's refusal (ok=False, FeatureReply.error)
                self.reject(key, refusal or "refused")
            return reply

        self._cleanup.append(self.bus.serve(key, guarded, None))

    @property
    def running(self) -> bool:
        return not self.stop_event.is_set()

    def receive(self, sub: Subscription[M], poll_s: float = 0.2) -> Iterator[M]:
        """Messages from `sub` until the service stops."""
        while self.running:
            msg = sub.recv(poll_s)
            if msg is not None:
                yield msg

    def receive_fair(
        self, subs: Sequence[Subscription], per_turn: int | Sequence[int] = 16, poll_s: float = 0.2
    ) -> Iterator[tuple[Subscription, list[Any]]]:
        """(input, messages) from several inputs until the service stops: round-robin, up to `per_turn`
        messages of each input per turn, waiting only while every input is empty (common/inbox.py)."""
        sched = FairScheduler(subs, per_turn)
        for i, batch in sched.run(lambda: self.running, poll_s):
            yield subs[i], batch

    @contextlib.contextmanager
    def handling(self, what: Any = None) -> Iterator[None]:
        """Run one unit of work; an exception is logged, counted and swallowed so the service goes on."""
        try:
            yield
        except Exception as e:
            desc = getattr(what, "kind", type(what).__name__ if what is not None else "work")
            self.record_error(f"{desc}: {type(e).__name__}: {e}")
            self.log.exception("failed to handle %s", desc)

    def record_error(self, text: str) -> None:
        self.errors += 1
        self.last_error = text[:500]

    def reject(self, key: str, text: str) -> None:
        """Count one refused input on `key`, under the field its error names (``ProposalSet.image_size``)."""
        self.rejected.add(reason_of(text))
        self.rejected_by_key[key] = self.rejected_by_key.get(key, 0) + 1

    def count(self, name: str, inc: float = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + inc

    # --- status -------------------------------------------------------------------------------
    def status(self) -> ServiceStatus:
        decode_errors = sum(s.stats.decode_errors for s in self.inputs)
        last = self.last_error or next((s.stats.last_error for s in self.inputs if s.stats.last_error), "")
        counters = dict(self.counters)
        reasons = dict(self.rejected.counts)
        for s in self.inputs:
            counters[f"in.{s.key}.lost"] = s.stats.lost
            counters[f"in.{s.key}.dropped"] = s.stats.dropped
            counters[f"in.{s.key}.received"] = s.stats.received
            counters[f"in.{s.key}.rejected"] = s.stats.decode_errors
            counters[f"in.{s.key}.seq_jumps"] = s.stats.seq_jumps
            for r, n in s.stats.reasons.counts.items():
                reasons[r] = reasons.get(r, 0) + n
            counters[f"in.{s.key}.queued"] = s.pending()
            for name in ("spilled", "overflow", "coalesced"):  # reliable spill, refused, newest-per-key
                if getattr(s.stats, name):
                    counters[f"in.{s.key}.{name}"] = getattr(s.stats, name)
        for key, n in self.rejected_by_key.items():
            counters[f"in.{key}.rejected"] = n
        for key, n in self.bus.queries_refused.items():
            counters[f"serve.{key}.busy"] = n
        return ServiceStatus(
            service=self.name,
            instance=self.instance,
            host=socket.gethostname(),
            pid=os.getpid(),
            started=self.started,
            uptime_s=time.time() - self.started,
            state=self.state,
            messages_in=sum(s.stats.received for s in self.inputs),
            messages_out=sum(p.stats.sent for p in self.outputs),
            errors=self.errors + decode_errors,
            dropped=sum(s.stats.dropped + s.stats.lost + s.stats.overflow for s in self.inputs),
            skipped=self.skipped,
            last_error=last,
            counters=counters,
            config=self.config.model_dump(mode="json"),
            rejected=self.rejected.total + decode_errors,
            rejected_reasons=reasons,
        )

    # --- lifecycle ----------------------------------------------------------------------------
    def stop(self) -> None:
        self.stop_event.set()

    def install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop())

    def start(self) -> None:
        """Declare everything (without running the loop)."""
        self.setup()
        self._cleanup.append(
            self.bus.serve(self.keys.status(self.name, self.instance), lambda _req: self.status())
        )
        self._cleanup.append(self.bus.token(self.keys.alive(self.name, self.instance)))
        self.state = "running"
        self.log.info("%s/%s running", self.name, self.instance)

    def run(self, install_signals: bool = True) -> None:
        if install_signals:
            self.install_signal_handlers()
        self.start()
        try:
            self.loop()
        finally:
            self.shutdown()

    def run_in_thread(self) -> threading.Thread:
        """Start and loop in a background thread (tests and single-process runs)."""
        self.start()

        def body() -> None:
            try:
                self.loop()
            finally:
                self.shutdown()

        t = threading.Thread(target=body, name=f"{self.name}-loop", daemon=True)
        t.start()
        return t

    def shutdown(self) -> None:
        if self.state == "stopped":
            return
        self.state = "stopping"
        self.stop_event.set()
        with contextlib.suppress(Exception):
            self.teardown()
        for fn in reversed(self._cleanup):
            with contextlib.suppress(Exception):
                fn()
        for s in self.inputs:
            with contextlib.suppress(Exception):
                s.close()
        self.state = "stopped"
        self.log.info("%s/%s stopped", self.name, self.instance)
