"""What the shield knows about each person's occupancy stream at cycle time.

The shield trusts nothing it cannot check: the Inbox rejects malformed, wrong-shaped, NaN, stale and
out-of-order messages (counted by reason); this subclass also remembers *when* and *on which key* a
message was rejected, because a rejected newest message means the newest information is missing,
so the older valid one must not keep the robot going. The same holds for the producer's roster (RosterInbox)."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from shared.inbox import Inbox, M, Received
from shared.keys import chunk
from shared.messages import Occupancy, Roster

DELETED_MEMORY_S = 10.0  # how long a DELETE is remembered (rosters older than that are untrusted anyway)


@dataclass(frozen=True)
class StreamState:
    """One occupancy key: its newest valid message (or None), its newest rejection and, for a key its
    producer deleted (the person left), when that DELETE arrived (monotonic s)."""

    key: str
    human: str
    rec: Received[Occupancy] | None
    last_reject_mono: float | None
    deleted_mono: float | None = None


@dataclass(frozen=True)
class RosterState:
    """The producer's roster key: its newest valid Roster (or None) and its newest rejection (monotonic s)."""

    rec: Received[Roster] | None
    last_reject_mono: float | None


class RejectAwareInbox(Inbox[M]):
    """Inbox that also records the last rejection per key."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        self._rej_lock = threading.Lock()
        self._rejected: dict[str, float] = {}
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]

    def handle(self, key: str, payload: bytes) -> Received[M] | None:
        rec = super().handle(key, payload)
        if rec is None:
            with self._rej_lock:
                self._rejected[key] = time.monotonic()
        return rec

    def forget(self, key: str) -> None:
        super().forget(key)
        with self._rej_lock:
            self._rejected.pop(key, None)

    def rejections(self) -> dict[str, float]:
        with self._rej_lock:
            return dict(self._rejected)


class OccupancyInbox(RejectAwareInbox[Occupancy]):
    """Occupancy of every person, with the last rejection per key and the recent DELETEs: a roster that
    arrived before a person's DELETE may still name them (motion sends the roster first, but two
    subscriptions' callbacks can run in either order), which is not a person without sets."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        self._deleted: dict[str, float] = {}
        super().__init__(*args, **kwargs)

    def handle(self, key: str, payload: bytes) -> Received[Occupancy] | None:
        rec = super().handle(key, payload)
        if rec is not None:
            with self._rej_lock:
                self._deleted.pop(key, None)
        return rec

    def forget(self, key: str) -> None:
        super().forget(key)
        with self._rej_lock:
            self._deleted[key] = time.monotonic()

    def streams(self) -> list[StreamState]:
        latest = self.latest()
        rejected = self.rejections()
        now = time.monotonic()
        with self._rej_lock:
            for key in [k for k, t in self._deleted.items() if now - t > DELETED_MEMORY_S]:
                del self._deleted[key]
            deleted = dict(self._deleted)
        out = []
        for key in sorted(set(latest) | set(rejected) | set(deleted)):
            rec = latest.get(key)
            human = rec.msg.human if rec is not None else _human_of(key)
            out.append(StreamState(key, human, rec, rejected.get(key), None if rec is not None else deleted.get(key)))
        return out


class RosterInbox(RejectAwareInbox[Roster]):
    """The producer's roster (one key)."""

    def state(self) -> RosterState:
        latest = list(self.latest().values())
        rejected = list(self.rejections().values())
        return RosterState(max(latest, key=lambda r: r.t_rx_mono, default=None), max(rejected, default=None))


def _human_of(key: str) -> str:
    try:
        return chunk(key, 2)
    except IndexError:
        return key
