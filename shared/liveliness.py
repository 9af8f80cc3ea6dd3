"""Liveliness tokens ``hrc/alive/<service>/<instance>`` and a watcher of who is alive."""
from __future__ import annotations

import logging
import threading

import zenoh

from shared import keys

log = logging.getLogger(__name__)


def declare_alive(session: zenoh.Session, service: str, instance: str) -> zenoh.LivelinessToken:
    """Announce this process; the router drops the token within ms of a crash (lease on a hang)."""
    return session.liveliness().declare_token(keys.alive(service, instance))


class AliveWatcher:
    """Set of alive ``service/instance`` names, kept current by a liveliness subscriber (history on)."""

    def __init__(self, session: zenoh.Session, pattern: str = keys.ALL_ALIVE) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(pattern, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        name = "/".join(str(sample.key_expr).split("/")[2:4])
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)
        log.info("liveliness %s %s", "up" if sample.kind == zenoh.SampleKind.PUT else "DOWN", name)

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def service_alive(self, service: str) -> bool:
        with self._lock:
            return any(n.split("/")[0] == service for n in self._alive)

    def undeclare(self) -> None:
        self._sub.undeclare()
