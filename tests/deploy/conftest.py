"""SIGTERM (CI timeouts) unwinds like Ctrl-C while these tests run, so fixtures still kill their
processes and delete their network namespaces."""
from __future__ import annotations

import signal
from collections.abc import Iterator

import pytest


@pytest.fixture(scope="module", autouse=True)
def _sigterm_unwinds() -> Iterator[None]:
    def _raise(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, _raise)
    yield
    signal.signal(signal.SIGTERM, old)
