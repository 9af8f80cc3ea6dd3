"""Stereo pairing of camera frames for image backends: the two views of one capture tick.

The camera service stamps both views of a tick with the same capture stamp and seq; a pair is emitted
when both cameras have a frame of the same seq whose stamps agree within ``tolerance_s``. Older
unpaired frames are dropped (counted), so a lost frame never delays the next pair."""
from __future__ import annotations

from shared.messages import Frame
from shared.metrics import Counters


class StereoPairer:
    """Pairs frames of ``cams`` (exactly two) by seq, checking their capture stamps agree."""

    def __init__(self, cams: tuple[str, str], counters: Counters, tolerance_s: float = 0.005) -> None:
        self.cams = cams
        self.counters = counters
        self.tolerance_s = tolerance_s
        self._pending: dict[str, dict[int, Frame]] = {c: {} for c in cams}

    def add(self, frame: Frame) -> tuple[Frame, Frame] | None:
        """Add one frame; returns (frame of cams[0], frame of cams[1]) when its tick is complete."""
        if frame.cam not in self._pending:
            self.counters.inc("pairing.unknown_cam")
            return None
        self._pending[frame.cam][frame.seq] = frame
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
        self.counters.inc("pairing.pairs")
        return pair
