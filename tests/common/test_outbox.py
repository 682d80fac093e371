"""The durable outbox (common/outbox.py): kept until acked, resent when due, bounded with counted overflow,
and what it holds survives a reopen (a restarted segmenter). Clock injected: no sleeping."""

from __future__ import annotations

import pytest

from common.outbox import Outbox, OutboxError, resend_due


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_kept_until_acked_and_survives_a_reopen(tmp_path):
    clock = Clock()
    box = Outbox(tmp_path / "o.db", clock=clock)
    for i in range(5):
        box.add(f"s{i}", "k", b"x" * 10)
    box.add("s0", "k", b"x" * 10)  # the same id again: kept once
    assert box.ack(["s1", "s3", "unknown"]) == 2
    assert box.stats() == {
        "pending": 3, "bytes": 30, "overflow": 0, "acked": 2, "resent": 0, "refused": 0, "armed": 0
    }  # fmt: skip
    box.arm()
    box.close()
    again = Outbox(tmp_path / "o.db", clock=clock)
    assert again.stats()["pending"] == 3 and again.stats()["acked"] == 2 and again.armed
    clock.t += 10
    assert [e.id for e in again.due(5.0)] == ["s0", "s2", "s4"]  # oldest first
    again.close()


def test_due_only_after_resend_after_s_since_the_last_sending(tmp_path):
    clock = Clock()
    box = Outbox(tmp_path / "o.db", clock=clock)
    box.add("a", "k", b"1")
    assert box.due(2.0) == []
    clock.t += 2.5
    assert [e.id for e in box.due(2.0)] == ["a"]
    box.mark_sent(["a"])
    assert box.due(2.0) == []
    clock.t += 2.5
    assert box.due(2.0)[0].attempts == 1


def test_bounded_with_counted_overflow_oldest_first(tmp_path):
    box = Outbox(tmp_path / "o.db", max_bytes=100, max_items=1000, clock=Clock())
    evicted = sum(box.add(f"s{i}", "k", b"x" * 30) for i in range(10))
    st = box.stats()
    assert st["pending"] == 3 and st["bytes"] == 90 and st["overflow"] == evicted == 7
    box.clock.t += 100
    assert [e.id for e in box.due(1.0)] == ["s7", "s8", "s9"]
    items = Outbox(tmp_path / "n.db", max_items=2, clock=Clock())
    for i in range(5):
        items.add(f"s{i}", "k", b"x")
    assert items.stats()["pending"] == 2 and items.stats()["overflow"] == 3


def test_resend_round_stops_at_the_first_unanswered_and_counts(tmp_path):
    clock = Clock()
    box = Outbox(tmp_path / "o.db", clock=clock)
    for i in range(4):
        box.add(f"s{i}", "k", bytes([i]))
    clock.t += 10
    answers = {"s0": True, "s1": False, "s2": None}
    sent = []

    def send(e):
        sent.append(e.id)
        return answers.get(e.id, True)

    res = resend_due(box, send, 5.0)
    assert res == {"resent": 1, "refused": 1, "unanswered": 1}
    assert sent == ["s0", "s1", "s2"]  # s3 waits for the next round: the receiver stopped answering
    st = box.stats()
    assert st["pending"] == 2 and st["resent"] == 1 and st["acked"] == 1 and st["refused"] == 1
    assert [e.id for e in box.due(5.0)] == ["s3"]  # s2 was just tried: it waits resend_after_s again


def test_bad_paths_and_bounds_are_clear_errors(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutboxError, match="cannot open"):
        Outbox(tmp_path / "file" / "o.db")
    with pytest.raises(OutboxError, match="max_bytes"):
        Outbox(tmp_path / "o.db", max_bytes=0)
