"""Data-rate watchdog: the primary failure signal (liveliness needs a whole lease to see a hang)."""
from __future__ import annotations

import threading
import time


class Watchdog:
    """Tracks the last arrival per stream; ``expired(name)`` once nothing came for ``timeout_s``.

    Uses the monotonic clock: arrival times, not capture stamps (those are checked for staleness by
    the consumer separately)."""

    def __init__(self, timeout_s: float) -> None:
        if timeout_s <= 0:
            raise ValueError("watchdog timeout must be positive")
        self.timeout_s = timeout_s
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def feed(self, name: str, now: float | None = None) -> None:
        with self._lock:
            self._last[name] = time.monotonic() if now is None else now

    def age(self, name: str, now: float | None = None) -> float:
        """Seconds since the last feed (inf if never fed)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            t = self._last.get(name)
        return float("inf") if t is None else now - t

    def expired(self, name: str, now: float | None = None) -> bool:
        return self.age(name, now) > self.timeout_s

    def forget(self, name: str) -> None:
        with self._lock:
            self._last.pop(name, None)

    def names(self) -> list[str]:
        with self._lock:
            return list(self._last)
