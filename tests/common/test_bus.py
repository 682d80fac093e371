"""Delivery semantics under an overloaded consumer, and a service that survives bad input.

LATEST: old frames are dropped in favour of the newest, and every drop is counted and visible in status.
RELIABLE: nothing is dropped; what a slow consumer cannot hold in memory waits on disk, in order, and the
producer (Zenoh's receive thread) never waits; past the spill's limit a sample is refused and counted.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from fixtures.net import free_port, unique_prefix, wait_until
from transport_helpers import bridge_args, listen_config, spawn

from common.bus import BusConfig, Delivery, MemoryBus, MemoryNetwork, ZenohBus, key_matches
from common.codec import Codec
from common.config import ServiceConfig
from common.messages import CameraIntrinsics, Frame, ServiceStatus
from common.service import Service

K = CameraIntrinsics(width=4, height=4, fx=1.0, fy=1.0, cx=1.5, cy=1.5)
SOURCE = "synthetic:frames=3,width=160,height=120,objects=2"


def tiny_frame(seq: int) -> Frame:
    return Frame(
        camera_id="c",
        seq=seq,
        intrinsics=K,
        color=np.zeros((4, 4, 3), np.uint8),
        depth=np.zeros((4, 4), np.uint16),
    )


class SlowConsumer(Service):
    """Handles one frame per `delay_s`: slower than the producer on purpose."""

    name = "consumer"

    def __init__(self, bus, key: str, delivery: Delivery, depth: int, delay_s: float):
        super().__init__(bus, ServiceConfig(instance="c1"))
        self.key, self.delivery, self.depth, self.delay_s = key, delivery, depth, delay_s
        self.seqs: list[int] = []

    def setup(self) -> None:
        self.frames = self.input(self.key, Frame, self.delivery, self.depth)

    def loop(self) -> None:
        for f in self.receive(self.frames, poll_s=0.05):
            with self.handling(f):
                time.sleep(self.delay_s)
                self.seqs.append(f.seq)


# --- in memory (same inbox code as zenoh) -----------------------------------------------------------


def test_memory_latest_keeps_the_newest_and_counts_every_drop():
    net = MemoryNetwork()
    with MemoryBus(network=net) as a, MemoryBus(network=net) as b:
        node = SlowConsumer(b, b.keys.frame("c"), Delivery.LATEST, depth=1, delay_s=0.0)
        node.start()  # declared, not looping: nobody consumes yet
        pub = a.publisher(a.keys.frame("c"), Frame, Delivery.LATEST)
        for i in range(50):
            pub.put(tiny_frame(i))
        assert node.frames.pending() == 1
        assert node.frames.recv(0.1).seq == 49  # the newest survived
        st = node.status()
        assert st.dropped == 49 and st.counters[f"in.{node.key}.dropped"] == 49 and st.messages_in == 1
        # and the same figures through the status queryable
        st2 = a.request_one(a.keys.status("consumer", "c1"), None, ServiceStatus)
        assert st2.dropped == 49
        node.shutdown()


def test_memory_reliable_never_drops_and_never_blocks_the_producer():
    net = MemoryNetwork()
    with MemoryBus(network=net) as a, MemoryBus(network=net) as b:
        node = SlowConsumer(b, b.keys.frame("c"), Delivery.RELIABLE, depth=4, delay_s=0.002)
        node.run_in_thread()
        pub = a.publisher(a.keys.frame("c"), Frame, Delivery.RELIABLE)
        for i in range(200):
            pub.put(tiny_frame(i))
            assert len(node.frames._inbox.items) <= 4  # bounded memory: the rest waits on disk
        assert node.frames.stats.spilled > 0  # the producer never waited for the slow consumer
        assert wait_until(lambda: len(node.seqs) == 200, 10)
        assert node.seqs == list(range(200))  # every frame, in order, through the spill
        st = node.status()
        assert st.dropped == 0 and st.counters[f"in.{node.key}.spilled"] == node.frames.stats.spilled
        node.stop()


def test_key_matching_of_the_memory_bus():
    assert key_matches("ws/cam/*/frame", "ws/cam/c1/frame")
    assert key_matches("ws/**", "ws/cam/c1/frame")
    assert not key_matches("ws/cam/*/frame", "ws/cam/c1/semantic")


# --- two OS processes over zenoh ----------------------------------------------------------------------


def run_overloaded(
    delivery: str, frames: int, depth: int, delay_s: float
) -> tuple[SlowConsumer, ServiceStatus, str]:
    port, prefix = free_port(), unique_prefix()
    bus = ZenohBus(listen_config(port, prefix))
    node = SlowConsumer(bus, bus.keys.frame("cam0"), Delivery(delivery), depth, delay_s)
    node.run_in_thread()
    args = ["--source", SOURCE, "--rate", "0", "--loop", "--max-frames", str(frames), "--delivery", delivery]
    proc = spawn(bridge_args(port, prefix, *args, "--wait-subscriber", "30"))
    try:
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0, out
        wait_until(lambda: node.frames.pending() == 0 and (not node.seqs or node.seqs[-1] == frames - 1), 10)
        time.sleep(delay_s * 2)  # the last one is being handled
        status = bus.request_one(bus.keys.status("consumer", "c1"), None, ServiceStatus, timeout=5)
    finally:
        node.stop()
        time.sleep(0.2)
        bus.close()
    return node, status, out


@pytest.mark.timeout(180)
def test_zenoh_latest_drops_old_frames_and_counts_them():
    frames = 60
    node, st, out = run_overloaded("latest", frames, depth=1, delay_s=0.03)
    stats = node.frames.stats
    assert node.seqs == sorted(node.seqs) and len(set(node.seqs)) == len(node.seqs)
    assert len(node.seqs) < frames, "the consumer was meant to be overloaded"
    assert stats.dropped > 0, "keep-latest must have overwritten frames"
    # every frame up to the newest seen is accounted for: handled, overwritten here, or lost on the way
    assert stats.received + stats.dropped + stats.lost == node.seqs[-1] + 1, stats
    # the newest frames are the ones kept (DROP congestion control may lose the very tail on the way, which
    # no subscriber can count until a later sample arrives)
    assert node.seqs[-1] >= frames - 5, node.seqs
    assert st.dropped == stats.dropped + stats.lost > 0 and st.messages_in == stats.received
    assert st.counters[f"in.{node.key}.dropped"] == stats.dropped


@pytest.mark.timeout(180)
def test_zenoh_reliable_delivers_everything_to_a_slow_consumer():
    frames = 40
    node, st, out = run_overloaded("reliable", frames, depth=2, delay_s=0.02)
    assert node.seqs == list(range(frames)), out
    assert st.dropped == 0 and st.messages_in == frames and st.errors == 0


@pytest.mark.timeout(60)
def test_bad_input_is_counted_and_the_service_keeps_running():
    import zenoh

    from common.bus import zenoh_config

    port, prefix = free_port(), unique_prefix()
    bus = ZenohBus(listen_config(port, prefix))
    node = SlowConsumer(bus, bus.keys.frame("cam0"), Delivery.RELIABLE, depth=16, delay_s=0.0)
    node.run_in_thread()
    raw = zenoh.open(zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)))
    try:
        good = Codec().encode(tiny_frame(7))
        body = msgpack.unpackb(good)
        bad = [
            good[: len(good) // 2],  # truncated msgpack
            msgpack.packb({**body, "schema_version": 99}),  # wrong schema version
            msgpack.packb({**body, "seq": "seven"}),  # wrong type
            msgpack.packb({**body, "color": {**body["color"], "shape": [-3, 4]}}),  # absurd shape
            msgpack.packb(
                {**body, "depth": {"$nd": "raw", "dtype": "|u1", "shape": [500_000_000], "data": b"x"}}
            ),
            b"\x00\xff garbage",
        ]
        pub = raw.declare_publisher(bus.keys.frame("cam0"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 10)
        for b in bad:
            pub.put(b)
        pub.put(good)
        assert wait_until(lambda: node.seqs == [7], 10), "the good frame after the bad ones was handled"
        st = bus.request_one(bus.keys.status("consumer", "c1"), None, ServiceStatus, timeout=5)
        assert st.state == "running" and st.errors == len(bad) and st.messages_in == 1
        assert node.frames.stats.decode_errors == len(bad)
        assert "not valid msgpack" in st.last_error  # the first error, naming what was wrong
    finally:
        raw.close()
        node.stop()
        time.sleep(0.2)
        bus.close()


def test_service_counts_a_handler_exception_and_goes_on():
    net = MemoryNetwork()
    with MemoryBus(network=net) as a, MemoryBus(network=net) as b:

        class Picky(SlowConsumer):
            def loop(self) -> None:
                for f in self.receive(self.frames, poll_s=0.05):
                    with self.handling(f):
                        if f.seq % 2:
                            raise ValueError(f"odd seq {f.seq}")
                        self.seqs.append(f.seq)

        node = Picky(b, b.keys.frame("c"), Delivery.RELIABLE, depth=8, delay_s=0)
        t = node.run_in_thread()
        pub = a.publisher(a.keys.frame("c"), Frame)
        for i in range(6):
            pub.put(tiny_frame(i))
        assert wait_until(lambda: node.errors == 3 and len(node.seqs) == 3, 5)
        assert node.seqs == [0, 2, 4] and "odd seq 5" in node.status().last_error
        assert t.is_alive()
        node.stop()


def test_reliable_inbox_past_its_spill_limit_refuses_and_counts():
    net = MemoryNetwork()
    cfg = BusConfig(spill_max_mb=0.001)  # ~1 KiB of disk: a few tiny frames
    with MemoryBus(network=net) as a, MemoryBus(cfg, network=net) as b:
        sub = b.subscribe(b.keys.frame("c"), Frame, Delivery.RELIABLE, depth=1)
        pub = a.publisher(a.keys.frame("c"), Frame, Delivery.RELIABLE)
        for i in range(50):
            pub.put(tiny_frame(i))  # returns at once: nobody consumes
        st = sub.stats
        assert st.overflow > 0 and 1 + st.spilled + st.overflow == 50
        got = [sub.recv(0.1).seq for _ in range(1 + st.spilled)]
        assert got == list(range(len(got)))  # what was kept is the oldest, in order
        assert sub.recv(0.0) is None
        sub.close()
