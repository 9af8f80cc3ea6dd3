"""Receive side of the wire: decode, validate, reject (log + counter), keep what is valid.

Every service receives through an :class:`Inbox`, so malformed, wrong-shaped, NaN, stale and
out-of-order messages are handled the same way everywhere: counted by reason and dropped, which a
consumer then sees as *missing* (its watchdog fires), never as valid."""
from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import zenoh

from shared.codec import decode
from shared.errors import WireError
from shared.messages import Stamped, WireModel
from shared.metrics import Counters

M = TypeVar("M", bound=WireModel)
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Received(Generic[M]):
    key: str
    msg: M
    t_rx: float  # UNIX time of arrival
    t_rx_mono: float


class Inbox(Generic[M]):
    """Subscriber that keeps the valid messages of ``cls`` on ``pattern``.

    ``max_age_s``: reject when ``now - msg.stamp`` exceeds it (stale). ``queue``: keep up to this many
    in arrival order for :meth:`get` (0: only the latest per key). ``key_of``: the key a message must
    arrive on (e.g. ``lambda m: keys.pose3d(m.human)``); another is rejected as ``key``, since access
    control grants keys, not payloads, and a payload naming someone else would stand in for them."""

    def __init__(
        self,
        session: zenoh.Session | None,
        pattern: str,
        cls: type[M],
        counters: Counters,
        *,
        max_age_s: float | None = None,
        queue: int = 0,
        name: str = "",
        logger: logging.Logger | None = None,
        key_of: Callable[[M], str] | None = None,
    ) -> None:
        self.cls = cls
        self.key_of = key_of
        self.counters = counters
        self.max_age_s = max_age_s
        self.name = name or cls.__name__.lower()
        self._log = logger or log
        self._latest: dict[str, Received[M]] = {}
        self._last_order: dict[str, tuple[float, int]] = {}
        self._q: collections.deque[Received[M]] = collections.deque(maxlen=max(queue, 1))
        self._use_queue = queue > 0
        self._cv = threading.Condition()
        # session None: no subscription; feed payloads through handle() (tests, replays).
        self._sub = session.declare_subscriber(pattern, self._on_sample) if session is not None else None

    # Runs on a Zenoh thread: only decode and bookkeeping, no Zenoh calls (the docs forbid them).
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE:
            self.forget(key)
            return
        self.handle(key, sample.payload.to_bytes())

    def forget(self, key: str) -> None:
        """The producer deleted ``key`` (e.g. a person's track expired): drop what we hold for it."""
        with self._cv:
            known = self._latest.pop(key, None) is not None
            self._last_order.pop(key, None)
        self.counters.inc(f"deleted.{self.name}")
        self._log.info("%s deleted by its producer%s", key, "" if known else " (nothing held)")

    def handle(self, key: str, payload: bytes) -> Received[M] | None:
        """Validate one payload (also usable without Zenoh, e.g. in tests and replays)."""
        now, mono = time.time(), time.monotonic()
        self.counters.inc(f"received.{self.name}")
        try:
            msg = decode(self.cls, payload)
            if self.key_of is not None and (want := _key_or_none(self.key_of, msg)) != key:
                raise WireError("key", f"payload belongs on {want}")
            if isinstance(msg, Stamped):
                if self.max_age_s is not None and now - msg.stamp > self.max_age_s:
                    raise WireError("stale", f"capture stamp {now - msg.stamp:.3f} s old > {self.max_age_s} s")
                last = self._last_order.get(key)
                # Capture time must not go backwards (a restarted producer resets seq, not time).
                if last is not None and (msg.stamp < last[0] or (msg.stamp, msg.seq) == last):
                    raise WireError("out_of_order", f"stamp/seq {msg.stamp:.3f}/{msg.seq} after {last[0]:.3f}/{last[1]}")
                self._last_order[key] = (msg.stamp, msg.seq)
        except WireError as err:
            self.counters.reject(err.reason, key, err.detail, self._log)
            return None
        rec = Received(key, msg, now, mono)
        with self._cv:
            self._latest[key] = rec
            if self._use_queue:
                self._q.append(rec)
            self._cv.notify_all()
        self.counters.inc(f"accepted.{self.name}")
        return rec

    def latest(self) -> dict[str, Received[M]]:
        with self._cv:
            return dict(self._latest)

    def get(self, timeout: float | None) -> Received[M] | None:
        """Oldest queued message, waiting up to ``timeout`` s; None on timeout."""
        with self._cv:
            if not self._q:
                self._cv.wait(timeout)
            return self._q.popleft() if self._q else None

    def undeclare(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()


def _key_or_none(key_of: Callable[[M], str], msg: M) -> str | None:
    try:
        return key_of(msg)
    except ValueError:  # an id no key can hold
        return None
