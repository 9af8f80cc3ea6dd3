"""Counters (received / rejected by reason / published / late) and a cycle timer with percentiles."""
from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

log = logging.getLogger(__name__)


class Counters:
    """Thread-safe named counters; ``reject`` also logs (rate-limited per reason) why."""

    def __init__(self, log_every_s: float = 5.0) -> None:
        self._c: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self._last_log: dict[str, float] = {}
        self._log_every_s = log_every_s

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def reject(self, reason: str, key: str, detail: str, logger: logging.Logger | None = None) -> None:
        """Count a rejected message under ``rejected.<reason>`` and log it (at most every few seconds
        per reason, so a flood of bad input cannot flood the log)."""
        name = f"rejected.{reason}"
        with self._lock:
            self._c[name] += 1
            n = self._c[name]
            now = time.monotonic()
            due = now - self._last_log.get(name, -1e9) >= self._log_every_s
            if due:
                self._last_log[name] = now
        if due:
            (logger or log).warning("rejected %s on %s (%d so far): %s", reason, key, n, detail)

    def get(self, name: str) -> int:
        with self._lock:
            return self._c[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


class CycleTimer:
    """Keeps the last ``window`` durations of a fixed-rate loop; reports p50/p99 and overruns."""

    def __init__(self, period_s: float, window: int = 2000) -> None:
        self.period_s = period_s
        self._d: collections.deque[float] = collections.deque(maxlen=window)
        self.overruns = 0

    def add(self, seconds: float) -> None:
        self._d.append(seconds)
        if seconds > self.period_s:
            self.overruns += 1

    def percentiles_ms(self) -> tuple[float, float]:
        if not self._d:
            return 0.0, 0.0
        a = np.fromiter(self._d, dtype=float) * 1e3
        return float(np.percentile(a, 50)), float(np.percentile(a, 99))
