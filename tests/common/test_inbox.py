"""The subscription inboxes and the fair scheduler (common/inbox.py), driven directly: no network, no sleeps."""

from __future__ import annotations

import os
import threading

from common.bus import MemoryBus, MemoryNetwork, StreamStats
from common.inbox import DiskSpill, FairScheduler, FifoInbox, LatestInbox, NewestInbox, pack_attachment
from common.messages import ModelAnnouncement


def item(i: int, key: str = "k") -> tuple[str, bytes, bytes]:
    return key, f"payload-{i}".encode() * 10, pack_attachment("p", i)


def test_fifo_keeps_depth_in_memory_spills_the_rest_and_returns_all_in_order(tmp_path):
    box = FifoInbox(3, StreamStats(), tmp_path, 1 << 20)
    sent = [item(i) for i in range(21)]
    for i in range(20):
        box.push(sent[i])
    assert len(box.items) == 3 and box.spill.count == 17 and box.stats.spilled == 17
    out = [box.pop(0) for _ in range(10)]
    box.push(sent[20])  # spill not yet empty: a new sample queues behind the spilled ones
    out += [box.pop(0) for _ in range(11)]
    assert out == sent and box.pop(0) is None  # keys, payloads and attachments, in order
    assert box.spill.disk_bytes == 0  # read to the end: the file was truncated


def test_spill_rolls_segments_and_frees_read_ones(tmp_path):
    sp = DiskSpill(tmp_path, max_bytes=1 << 20, segment_bytes=500)
    for i in range(30):
        assert sp.put(("k", bytes([i]) * 100, None))
    assert len(sp.segments) > 3
    first = len(sp.segments)
    for i in range(15):
        assert sp.get() == ("k", bytes([i]) * 100, None)
    assert len(sp.segments) < first  # fully read segments were closed
    assert not sp.put(("k", b"x" * (2 << 20), None))  # past max_bytes: refused
    assert [sp.get()[1][0] for _ in range(15)] == list(range(15, 30)) and sp.get() is None


def test_fifo_overflow_is_counted_never_silent(tmp_path):
    box = FifoInbox(1, StreamStats(), tmp_path, 400)
    for i in range(10):
        box.push(item(i))
    st = box.stats
    assert st.overflow > 0 and 1 + st.spilled + st.overflow == 10


def test_newest_per_key_coalesces_and_counts():
    box = NewestInbox(2, StreamStats())
    for i in range(2000):
        box.push(item(i, "ann"))
    box.push(item(0, "other"))
    assert box.pending() == 2 and box.stats.coalesced == 1999
    assert box.pop(0)[1] == item(1999)[1] and box.pop(0)[0] == "other"
    box.push(item(1, "a"))
    box.push(item(2, "b"))
    box.push(item(3, "c"))  # a third key past depth 2: the oldest key's sample goes, counted
    assert box.stats.dropped == 1 and [box.pop(0)[0] for _ in range(2)] == ["b", "c"]


def test_latest_keeps_newest_depth():
    box = LatestInbox(2, StreamStats())
    for i in range(5):
        box.push(item(i))
    assert box.stats.dropped == 3 and box.pop(0)[1] == item(3)[1]


def test_sequence_gaps_count_lost():
    box = FifoInbox(8, StreamStats())
    for i in (0, 1, 5, 6):
        box.push(item(i))
    assert box.stats.lost == 3


def test_one_senders_publishers_on_different_keys_are_not_gaps_of_each_other():
    # a segmenter publishes every camera's sets from one bus (one publisher id), a counter per key; a
    # wildcard subscriber sees them interleaved: no gap, while a real one on either key still counts
    box = FifoInbox(16, StreamStats())
    for i in range(4):
        box.push(item(i, "cam/a/proposals"))
        box.push(item(10 + i, "cam/b/proposals"))
    assert box.stats.lost == 0 and box.stats.seq_jumps == 0
    box.push(item(6, "cam/a/proposals"))
    assert box.stats.lost == 2


class FakeSource:
    def __init__(self, n: int):
        self.items = list(range(n))
        self.wakers: list[threading.Event] = []

    def take(self, n: int) -> list[int]:
        out, self.items = self.items[:n], self.items[n:]
        return out

    def add_waker(self, ev: threading.Event) -> None:
        self.wakers.append(ev)

    def remove_waker(self, ev: threading.Event) -> None:
        self.wakers.remove(ev)


def test_fair_scheduler_serves_a_quiet_input_in_the_first_turn_despite_a_flood():
    flood, quiet = FakeSource(2000), FakeSource(1)
    sched = FairScheduler([flood, quiet], per_turn=[32, 4])
    first = sched.turn()
    assert first == [(0, list(range(32))), (1, [0])]  # the quiet input did not wait behind 2,000
    second = sched.turn()
    assert second == [(0, list(range(32, 64)))]


def test_fair_scheduler_rotates_the_first_input_and_waits_only_when_idle():
    a, b = FakeSource(4), FakeSource(4)
    waits: list[float] = []
    stop = {"n": 0}

    def wait(ev: threading.Event, t: float) -> None:
        waits.append(t)
        stop["n"] += 1

    sched = FairScheduler([a, b], per_turn=2, wait=wait)
    order = [i for i, _ in sched.run(lambda: stop["n"] == 0, poll_s=0.2)]
    assert order == [0, 1, 1, 0]  # turn 1 starts at a, turn 2 at b
    assert waits == [0.2] and sched.idle_waits == 1  # no wait while work was queued
    assert not a.wakers and not b.wakers  # unregistered at the end


def test_subscriptions_wake_the_scheduler_and_decode_in_batches():
    net = MemoryNetwork()
    with MemoryBus(network=net) as pub_bus, MemoryBus(network=net) as sub_bus:
        sub = sub_bus.subscribe("t/ann", ModelAnnouncement, "newest", depth=4)
        ev = threading.Event()
        sub.add_waker(ev)
        pub = pub_bus.publisher("t/ann", ModelAnnouncement)
        for i in range(100):
            pub.put(ModelAnnouncement(version=f"v{i}", arch="lite", classes=["a"]))
        assert ev.is_set()
        got = sub.take(10)
        assert [m.version for m in got] == ["v99"] and sub.stats.coalesced == 99
        sub.close()


def test_newest_coalesces_per_publisher_so_a_flood_cannot_hide_another_senders_sample():
    """The nodes screen every model announcement's signature after the inbox: an attacker's flood on the
    same key must not replace the trainer's waiting announcement before it is screened."""
    net = MemoryNetwork()
    with (
        MemoryBus(network=net) as trainer,
        MemoryBus(network=net) as attacker,
        MemoryBus(network=net) as node,
    ):
        sub = node.subscribe("t/ann", ModelAnnouncement, "newest", depth=4)
        trainer.publisher("t/ann", ModelAnnouncement).put(
            ModelAnnouncement(version="good", arch="lite", classes=[])
        )
        flood = attacker.publisher("t/ann", ModelAnnouncement)
        for i in range(200):
            flood.put(ModelAnnouncement(version=f"evil{i}", arch="lite", classes=[]))
        got = [m.version for m in sub.take(10)]
        assert got == ["good", "evil199"] and sub.stats.coalesced == 199 and sub.stats.dropped == 0
        sub.close()


def test_spill_survives_short_gathered_writes(monkeypatch, tmp_path):
    """pwritev may write less than asked: the rest is written after it, nothing duplicated or skipped."""
    real = os.pwritev

    def short(fd: int, parts: list, off: int) -> int:  # at most 7 bytes per call
        return real(fd, [b"".join(bytes(p) for p in parts)[:7]], off)

    monkeypatch.setattr(os, "pwritev", short)
    sp = DiskSpill(tmp_path, 1 << 20)
    items = [("k/a", bytes(range(200)) * 3, b"att"), ("k/b", b"x" * 50, None), ("k/c", b"", b"")]
    for it in items:
        assert sp.put(it)
    assert [sp.get() for _ in items] == items
    sp.close()
