"""A reliable Zenoh subscription under a burst: what does not fit the inbox's memory part spills to disk (now
written gathered, common/inbox.py) and comes back complete, in order, with the data intact."""

from __future__ import annotations

import numpy as np
from fixtures.net import free_port, loopback_config, unique_prefix, wait_until

from common.bus import Delivery, ZenohBus
from common.messages import CameraIntrinsics, Frame

K = CameraIntrinsics(width=4, height=4, fx=1.0, fy=1.0, cx=1.5, cy=1.5)


def frame(seq: int) -> Frame:
    color = np.full((4, 4, 3), seq % 256, np.uint8)
    return Frame(camera_id="c", seq=seq, intrinsics=K, color=color, depth=np.zeros((4, 4), np.uint16))


def pair() -> tuple[ZenohBus, ZenohBus]:
    ep, prefix = f"tcp/127.0.0.1:{free_port()}", unique_prefix()
    return ZenohBus(loopback_config([ep], prefix=prefix)), ZenohBus(loopback_config(connect=[ep], prefix=prefix))


def test_a_burst_past_the_inbox_keeps_order_and_loses_nothing():
    rx, tx = pair()
    try:
        key = rx.keys.frame("c")
        sub = rx.subscribe(key, Frame, Delivery.RELIABLE, depth=4)
        pub = tx.publisher(key, Frame, Delivery.RELIABLE)
        wait_until(pub.matching, 10, what="the subscriber to match")
        n = 400
        for i in range(n):  # nobody reads meanwhile: the inbox holds 4, the rest spills
            pub.put(frame(i))
        wait_until(lambda: sub.pending() == n, 20, what="the whole burst to reach the inbox")
        got = [sub.recv(1.0) for _ in range(n)]
        assert [f.seq for f in got] == list(range(n))
        assert all(int(f.color[0, 0, 0]) == i % 256 for i, f in enumerate(got))
        st = sub.stats
        assert st.spilled == n - 4 and st.lost == 0 and st.overflow == 0 and st.received == n
        assert sub.recv(0.05) is None
    finally:
        tx.close()
        rx.close()

