"""Live frames first: the recognizer's bulk work (the labeler's feature requests) waits for the live stream.

Thread-level only, no bus: the node calls `LiveFirst.live()` around each frame and `LiveFirst.wait()` before
each batch of a feature request, which it answers on a thread of lower OS priority (node.py, feature_nice).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class LiveFirst:
    """Bulk work yields to a live stream. The labeler's feature requests after a deploy are minutes of work (a
    demo's 11,881 stored proposals); run beside a 10 fps live stream on the same two cores they made it skip
    28 of 180 frames at a 212 ms median latency. Each feature batch waits until no frame is being recognised
    and none has ended for `quiet_s` (a batch between two frames still holds the CPU the next one needs), at
    most `max_wait_s`: a stream that never pauses cannot starve the labeler (one batch per `max_wait_s`
    still runs; its requests time out only after 60 s)."""

    def __init__(self, max_wait_s: float, quiet_s: float = 0.0, clock: Callable[[], float] = time.monotonic):
        self.max_wait_s, self.quiet_s, self._clock = max_wait_s, quiet_s, clock
        self._cond = threading.Condition()
        self._live = 0
        self._last_end = -math.inf
        self.waits = 0  # batches that found the stream busy
        self.timeouts = 0  # ... and ran anyway after max_wait_s

    @contextmanager
    def live(self) -> Iterator[None]:
        with self._cond:
            self._live += 1
        try:
            yield
        finally:
            with self._cond:
                self._live -= 1
                self._last_end = self._clock()
                self._cond.notify_all()

    def _busy_for(self) -> float:
        """Seconds until the stream counts as quiet (0: now; inf while a frame is in progress)."""
        if self._live:
            return math.inf
        return max(0.0, self._last_end + self.quiet_s - self._clock())

    def wait(self) -> None:
        """Return once the stream is quiet, or after max_wait_s."""
        if self.max_wait_s <= 0:
            return
        with self._cond:
            busy = self._busy_for()
            if busy == 0:
                return
            self.waits += 1
            deadline = self._clock() + self.max_wait_s
            while busy > 0:
                left = deadline - self._clock()
                if left <= 0:
                    self.timeouts += 1
                    return
                self._cond.wait(min(busy, left))
                busy = self._busy_for()
