"""Stereo frame pairing by seq with a stamp check."""
from __future__ import annotations

import time

from services.pose2d.pairing import StereoPairer
from shared.messages import Frame
from shared.metrics import Counters


def _f(cam, seq, stamp):
    return Frame(seq=seq, stamp=stamp, cam=cam, width=1, height=1, encoding="bgr8", data=b"\0\0\0")


def test_pairs_by_seq_drops_lost_and_mismatched():
    c = Counters()
    p = StereoPairer(("a", "b"), c)
    t = time.time() - 1
    assert p.add(_f("a", 1, t)) is None
    pair = p.add(_f("b", 1, t))
    assert pair is not None and [f.cam for f in pair] == ["a", "b"] and pair[0].seq == 1
    p.add(_f("a", 2, t + 0.04))  # b's frame 2 is lost
    p.add(_f("b", 3, t + 0.08))
    pair = p.add(_f("a", 3, t + 0.08))
    assert pair is not None and pair[0].seq == 3 and c.get("pairing.dropped") == 1
    p.add(_f("a", 4, t + 0.12))
    assert p.add(_f("b", 4, t + 0.2)) is None and c.get("pairing.stamp_mismatch") == 1
    assert p.add(_f("x", 5, t)) is None and c.get("pairing.unknown_cam") == 1
    assert c.get("pairing.pairs") == 2


def test_a_silent_camera_costs_a_bounded_queue_and_pairs_never_go_back():
    from services.pose2d.pairing import MAX_PENDING

    c = Counters()
    p = StereoPairer(("a", "b"), c)
    t = time.time() - 100
    for s in range(1500):  # 60 s of cam a alone (cam b dead): only the newest frames wait
        assert p.add(_f("a", s, t + 0.04 * s)) is None
    assert len(p._pending["a"]) == MAX_PENDING and c.get("pairing.dropped") == 1500 - MAX_PENDING
    pair = p.add(_f("b", 1499, t + 0.04 * 1499))  # cam b is back
    assert pair is not None and pair[0].seq == 1499
    # a pair older than the last one (its frames were held up on the way) is late, never emitted
    assert p.add(_f("a", 1490, t + 0.04 * 1490)) is None and p.add(_f("b", 1490, t + 0.04 * 1490)) is None
    assert c.get("pairing.late") == 2 and c.get("pairing.pairs") == 1
