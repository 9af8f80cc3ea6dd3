"""Stereo pairing of camera frames for image backends: the two views of one capture tick.

The camera service stamps both views of a tick with the same capture stamp and seq; a pair is emitted
when both cameras have a frame of the same seq whose stamps agree within ``tolerance_s``. Older
unpaired frames are dropped (counted), so a lost frame never delays the next pair."""
from __future__ import annotations

from shared.messages import Frame, SimTruth
from shared.metrics import Counters


MAX_PENDING = 8  # frames kept per camera waiting for their mate (0.32 s at 25 Hz): a silent camera costs no more


class StereoPairer:
    """Pairs frames of ``cams`` (exactly two) by seq, checking their capture stamps agree. At most
    :data:`MAX_PENDING` frames wait per camera (the oldest go first, counted), and a frame captured no later
    than the last pair is late (``pairing.late``): a pair never goes back in time."""

    def __init__(self, cams: tuple[str, str], counters: Counters, tolerance_s: float = 0.005) -> None:
        self.cams = cams
        self.counters = counters
        self.tolerance_s = tolerance_s
        self._pending: dict[str, dict[int, Frame]] = {c: {} for c in cams}
        self._last_stamp = float("-inf")

    def add(self, frame: Frame) -> tuple[Frame, Frame] | None:
        """Add one frame; returns (frame of cams[0], frame of cams[1]) when its tick is complete."""
        if frame.cam not in self._pending:
            self.counters.inc("pairing.unknown_cam")
            return None
        if frame.stamp <= self._last_stamp:
            self.counters.inc("pairing.late")
            return None
        pending = self._pending[frame.cam]
        pending[frame.seq] = frame
        while len(pending) > MAX_PENDING:
            del pending[min(pending, key=lambda s: pending[s].stamp)]
            self.counters.inc("pairing.dropped")
        other = self.cams[1] if frame.cam == self.cams[0] else self.cams[0]
        mate = self._pending[other].get(frame.seq)
        if mate is None:
            return None
        if abs(mate.stamp - frame.stamp) > self.tolerance_s:
            self.counters.inc("pairing.stamp_mismatch")
            del self._pending[frame.cam][frame.seq], self._pending[other][frame.seq]
            return None
        for c in self.cams:  # drop this tick and everything older: a pair never waits on a lost frame
            stale = [s for s in self._pending[c] if s < frame.seq]
            self.counters.inc("pairing.dropped", len(stale))
            for s in stale:
                del self._pending[c][s]
            self._pending[c].pop(frame.seq, None)
        pair = (frame, mate) if frame.cam == self.cams[0] else (mate, frame)
        self._last_stamp = max(frame.stamp, mate.stamp)
        self.counters.inc("pairing.pairs")
        return pair


class TruthGrouper:
    """Groups the simulator's per-person truth messages of one tick (same seq) for the sim backend.

    A tick's group is complete when every person seen in the last ``memory`` groups has sent its truth,
    when a newer seq arrives, or ``wait_s`` after its first message (:meth:`poll`); so a steady scene
    adds no latency and a person who leaves delays one tick by at most ``wait_s``. A truth for a tick
    already emitted is late: dropped and counted (``grouping.late``)."""

    def __init__(self, counters: Counters, wait_s: float = 0.02, memory: int = 3) -> None:
        self.counters = counters
        self.wait_s = wait_s
        self.memory = memory
        self._seq: int | None = None
        self._group: dict[str, SimTruth] = {}
        self._t_first = 0.0
        self._last_emitted = -1
        self._last_stamp = -float("inf")  # capture stamp of the last emitted group
        self._last_seen: dict[str, int] = {}  # human -> seq of the last group it was in

    def _expected(self) -> set[str]:
        return {h for h, s in self._last_seen.items() if s >= self._last_emitted - self.memory + 1}

    def _emit(self) -> list[SimTruth]:
        group = [self._group[h] for h in sorted(self._group)]
        for h in self._group:
            self._last_seen[h] = self._seq  # type: ignore[assignment]
        self._last_emitted = self._seq  # type: ignore[assignment]
        self._last_stamp = max(t.stamp for t in group)
        self._seq, self._group = None, {}
        return group

    def add(self, truth: SimTruth, now: float) -> list[list[SimTruth]]:
        """Add one truth; returns the groups completed by it (zero, one or two, oldest first)."""
        out: list[list[SimTruth]] = []
        if truth.seq <= self._last_emitted and truth.stamp > self._last_stamp:
            # A restarted camera counts seq from 0 again while time moves on: start over.
            self.counters.inc("grouping.producer_restart")
            if self._seq is not None:
                out.append(self._emit())
            self._last_emitted, self._last_seen = -1, {}
        if truth.seq <= self._last_emitted:
            self.counters.inc("grouping.late")
            # a new (or returning) person: waited for from the next tick on
            self._last_seen[truth.human] = max(self._last_seen.get(truth.human, -1), truth.seq)
            return out
        if self._seq is not None and truth.seq > self._seq:
            out.append(self._emit())
        if self._seq is None:
            self._seq, self._t_first = truth.seq, now
        self._group[truth.human] = truth
        if self._expected() <= set(self._group):
            out.append(self._emit())
        return out

    def poll(self, now: float) -> list[SimTruth] | None:
        """The pending group once ``wait_s`` has passed since its first message, else None."""
        if self._seq is not None and now - self._t_first >= self.wait_s:
            self.counters.inc("grouping.timeout")
            return self._emit()
        return None
