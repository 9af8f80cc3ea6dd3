"""Fixed-rate scheduling on the monotonic clock (no drift, no catch-up bursts).

Tick k is due at t0 + k * period. A loop that wakes more than one period after a tick was due
skips the missed ticks (they are counted as late) instead of publishing a burst of old frames.
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class RateTicker:
    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if period_s <= 0:
            raise ValueError("period must be positive")
        self.period = period_s
        self.clock = clock
        self.t0 = clock()
        self.k = 0
        self.late = 0  # ticks skipped because the loop was too slow

    def wait(self, stop: threading.Event) -> int | None:
        """Sleep until the next tick is due and return its index; None once ``stop`` is set."""
        due = self.t0 + self.k * self.period
        now = self.clock()
        if now - due >= self.period:
            missed = int(math.floor((now - due) / self.period))
            self.late += missed
            self.k += missed
            due = self.t0 + self.k * self.period
        if stop.wait(max(due - now, 0.0)) or stop.is_set():
            return None
        k = self.k
        self.k += 1
        return k
