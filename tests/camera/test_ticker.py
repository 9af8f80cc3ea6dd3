"""Fixed-rate ticker on a fake monotonic clock: no drift, missed ticks skipped and counted."""
from __future__ import annotations

import threading

import pytest

from services.camera.ticker import RateTicker


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class FakeStop(threading.Event):
    """wait() advances the fake clock instead of sleeping."""

    def __init__(self, clock: FakeClock) -> None:
        super().__init__()
        self.clock = clock

    def wait(self, timeout: float | None = None) -> bool:
        self.clock.now += timeout or 0.0
        return self.is_set()


def test_steady_schedule_and_late_ticks() -> None:
    clock = FakeClock()
    stop = FakeStop(clock)
    t = RateTicker(0.04, clock)
    due = []
    for _ in range(5):
        k = t.wait(stop)
        due.append((k, clock.now))
        clock.now += 0.01  # work well inside the period
    assert [k for k, _ in due] == [0, 1, 2, 3, 4]
    assert [n for _, n in due] == pytest.approx([100.0 + 0.04 * i for i in range(5)])
    assert t.late == 0
    clock.now += 0.13  # a stall: now 100.30; ticks 5 (100.20) and 6 (100.24) are over a period old
    k = t.wait(stop)
    assert k == 7 and t.late == 2  # tick 7 (due 100.28) runs at once, 5 and 6 are skipped
    assert clock.now == pytest.approx(100.30)
    assert t.wait(stop) == 8 and clock.now == pytest.approx(100.32)  # back on the original grid
    stop.set()
    assert t.wait(stop) is None
