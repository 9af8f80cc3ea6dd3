"""Separation and decision logic of one shield cycle (pure functions, no Zenoh)."""
from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.shield.config import ShieldSettings
from services.shield.decision import assess_stream, decide
from services.shield.separation import HumanSet, min_separation, window_capsules, window_pieces
from services.shield.workspace import RobotCapsules, parse_workspace
from tests.shield.factory import person_occupancy, pole_occupancy, stream

ROBOT_R = 0.1
ROBOT = RobotCapsules(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]), np.array([ROBOT_R]))
CFG = ShieldSettings(require_producer=True)
WINDOW = CFG.reaction_time_s + CFG.stopping_time_s


def expected_pole_clearance(x, r0, v, age, skew=CFG.max_future_s):
    # worst point of the window is its end: r0 + v (age + skew + T_r + T_s), the clocks skewed up to max_future_s
    return x - ROBOT_R - (r0 + v * (age + skew + WINDOW))


def pole_verdict(x, age, r0=0.05, v=2.0, mono_age=0.0, **kw):
    now = time.time()
    occ = pole_occupancy(x, r0, stamp=now - age, v_max=v, **kw)
    return assess_stream(stream(occ, t_rx_mono=100.0 - mono_age), now, 100.0, ROBOT, CFG)


@pytest.mark.parametrize("age", [0.0, 0.03, 0.11])
def test_clearance_closed_form_and_growth_with_age(age):
    v = pole_verdict(2.0, age)
    assert v.state == "CONTINUE"
    assert v.clearance_m == pytest.approx(expected_pole_clearance(2.0, 0.05, 2.0, age), abs=1e-5)  # epoch stamps resolve ~0.2 us: 2 m/s x that


def test_thresholds_continue_slow_stop():
    # place the pole so the predicted clearance lies just outside / inside each band
    def x_for(clearance, age=0.05):
        return clearance + ROBOT_R + 0.05 + 2.0 * (age + CFG.max_future_s + WINDOW)

    eps = 1e-4
    assert pole_verdict(x_for(CFG.slow_distance_m + eps), 0.05).state == "CONTINUE"
    assert pole_verdict(x_for(CFG.slow_distance_m - eps), 0.05).state == "SLOW"
    assert pole_verdict(x_for(CFG.stop_distance_m + eps), 0.05).state == "SLOW"
    assert pole_verdict(x_for(CFG.stop_distance_m - eps), 0.05).state == "STOP"
    assert pole_verdict(x_for(-0.3), 0.05).reason == "near"


def test_same_distance_older_data_is_more_cautious():
    x = ROBOT_R + 0.05 + 2.0 * (0.02 + CFG.max_future_s + WINDOW) + CFG.slow_distance_m + 0.05  # CONTINUE at 0.02 s
    assert pole_verdict(x, 0.02).state == "CONTINUE"
    assert pole_verdict(x, 0.02 + 0.05 / 2.0 + 0.01).state == "SLOW"  # 35 ms older: set grew 7 cm


def test_shield_speed_used_when_faster_than_producer():
    """A producer growing at 1.6 m/s does not lower the shield's own 2.0 m/s bound."""
    v = pole_verdict(2.0, 0.05, v=1.6)
    # steps grow at 1.6 from the message, the shield adds 2.0 m/s beyond each step offset
    h = HumanSet.from_occupancy(pole_occupancy(2.0, 0.05, stamp=time.time(), v_max=1.6))
    oldest = 0.05 + CFG.max_future_s
    s = min_separation(h, ROBOT, oldest, oldest + WINDOW, 2.0)
    assert v.clearance_m == pytest.approx(s.clearance, abs=1e-5)  # epoch stamps resolve ~0.2 us: 2 m/s x that
    assert s.clearance < expected_pole_clearance(2.0, 0.05, 1.6, 0.05)


def test_window_covers_gaps_between_steps():
    pieces = window_pieces(0.05, 0.27, np.arange(11) * 0.04)
    assert pieces[0] == (0.05, 0.08) and pieces[-1] == pytest.approx((0.24, 0.27))
    assert all(b == pytest.approx(c) for (_, b), (c, _) in zip(pieces, pieces[1:]))


def test_stale_data_stops_even_when_far():
    v = pole_verdict(20.0, CFG.max_data_age_s + 0.01)
    assert v.state == "STOP" and v.reason == "stale"


@settings(max_examples=60, deadline=None)
@given(x=st.floats(0.0, 50.0), extra_age=st.floats(1e-3, 5.0), ood=st.booleans(), fallback=st.booleans())
def test_stale_never_continue(x, extra_age, ood, fallback):
    now = time.time()
    occ = person_occupancy(x, stamp=now - CFG.max_data_age_s - extra_age, ood=ood, fallback=fallback)
    verdict, _ = decide([stream(occ, t_rx_mono=99.99)], now, 100.0, True, ROBOT, CFG)
    assert verdict.state == "STOP"


def test_watchdog_stops_when_arrivals_cease():
    v = pole_verdict(5.0, 0.02, mono_age=CFG.watchdog_s + 0.01)
    assert v.state == "STOP" and v.reason == "watchdog"
    assert pole_verdict(5.0, 0.02, mono_age=CFG.watchdog_s - 0.01).state == "CONTINUE"


@pytest.mark.parametrize("age", [-0.003, 0.0, 0.04])
def test_sets_grow_over_the_clock_skew_tolerated(age):
    """A stamp a few ms ahead is no fresher than a current one: with up to max_future_s of skew either way
    the data may be age + max_future_s old (before: the age was clamped to 0, the skew ignored)."""
    for skew in (0.005, 0.05):
        cfg = ShieldSettings(require_producer=True, max_future_s=skew)
        now = time.time()
        occ = pole_occupancy(2.0, 0.05, stamp=now - age, v_max=2.0)
        v = assess_stream(stream(occ, t_rx_mono=100.0), now, 100.0, ROBOT, cfg)
        assert v.clearance_m == pytest.approx(expected_pole_clearance(2.0, 0.05, 2.0, age, skew), abs=1e-5)


def test_future_stamp_stops():
    v = pole_verdict(5.0, -(CFG.max_future_s + 0.01))
    assert v.state == "STOP" and v.reason == "future_stamp"


def test_ood_without_fallback_stops_and_fallback_never_continues():
    now = time.time()
    far = person_occupancy(8.0, stamp=now - 0.02, ood=True)
    assert assess_stream(stream(far, t_rx_mono=100.0), now, 100.0, ROBOT, CFG).state == "STOP"
    fb = person_occupancy(8.0, stamp=now - 0.02, ood=True, fallback=True)
    v = assess_stream(stream(fb, t_rx_mono=100.0), now, 100.0, ROBOT, CFG)
    assert v.state == "SLOW" and v.reason == "fallback_sets"
    near = person_occupancy(0.3, stamp=now - 0.02, ood=True, fallback=True)
    assert assess_stream(stream(near, t_rx_mono=100.0), now, 100.0, ROBOT, CFG).state == "STOP"


def test_invalid_current_step_stops():
    valid = np.ones(11, bool)
    valid[0] = False
    v = pole_verdict(5.0, 0.02, valid=valid)
    assert v.state == "STOP" and v.reason == "invalid"


def test_invalid_later_steps_grow_from_the_last_valid_one():
    valid = np.zeros(11, bool)
    valid[0] = True
    v = pole_verdict(3.0, 0.02, valid=valid)
    # ISO radii grow at v either way, so the clearance is the same closed form
    assert v.clearance_m == pytest.approx(expected_pole_clearance(3.0, 0.05, 2.0, 0.02), abs=1e-5)  # epoch stamps resolve ~0.2 us: 2 m/s x that


def test_rejected_newest_message_stops_until_a_newer_valid_one():
    now = time.time()
    occ = person_occupancy(8.0, stamp=now - 0.02)
    assert assess_stream(stream(occ, t_rx_mono=99.99, reject_mono=99.995), now, 100.0, ROBOT, CFG).reason == "rejected"
    assert assess_stream(stream(occ, t_rx_mono=99.99, reject_mono=99.98), now, 100.0, ROBOT, CFG).state == "CONTINUE"
    # a key that only ever carried garbage holds STOP for reject_hold_s, then is ignored
    assert assess_stream(stream(None, t_rx_mono=0, reject_mono=99.9), now, 100.0, ROBOT, CFG).state == "STOP"
    assert assess_stream(stream(None, t_rx_mono=0, reject_mono=100.0 - CFG.reject_hold_s - 0.1), now, 100.0, ROBOT, CFG) is None


def test_cell_decision_no_data_producer_and_worst_person():
    now = time.time()
    assert decide([], now, 100.0, True, ROBOT, CFG)[0].reason == "no_data"
    far = stream(person_occupancy(8.0, stamp=now - 0.02, human="far"), t_rx_mono=100.0)
    near = stream(person_occupancy(0.9, stamp=now - 0.02, human="near"), t_rx_mono=100.0)
    assert decide([far], now, 100.0, True, ROBOT, CFG)[0].state == "CONTINUE"
    lost = decide([far], now, 100.0, False, ROBOT, CFG)[0]
    assert lost.state == "STOP" and lost.reason == "producer_lost"
    cell, per = decide([far, near], now, 100.0, True, ROBOT, CFG)
    assert cell.human == "near" and cell.state != "CONTINUE" and len(per) == 2
    assert cell.clearance_m == min(p.clearance_m for p in per)


def _escapes(occ, caps, start, vel, times, rng):
    """Fraction of sampled body points (joints and points along part axes) outside every capsule."""
    from shared.capsules import point_segment_distance
    a, b, r = caps
    pos = start[None] + vel[None] * times[:, None, None]  # [T, J, 3]
    pa, pb = pos[:, occ.part_joints[:, 0]], pos[:, occ.part_joints[:, 1]]
    lam = rng.uniform(0, 1, (len(times), len(occ.parts), 1))
    pts = np.concatenate([pa, pb, pa + lam * (pb - pa)], axis=1)  # [T, 3P, 3]
    d = point_segment_distance(pts[:, :, None], a[None, None], b[None, None]) - r
    return float((d.min(axis=2) > 1e-9).mean())


def test_window_capsules_cover_speed_bounded_motion():
    """Monte Carlo oracle: joints moving at <= v from inside their step-0 balls stay inside the
    window capsules at dense times (2 ms), including points along each part's axis; at 1.3 v
    straight out of the step-0 ball they must leave (the check is not vacuous)."""
    rng = np.random.default_rng(3)
    v = 2.0
    occ = person_occupancy(1.0, stamp=time.time(), v_max=v)
    h = HumanSet.from_occupancy(occ)
    tau_a, tau_b = 0.03, 0.03 + WINDOW
    caps = window_capsules(h, tau_a, tau_b, v)
    times = np.arange(tau_a, tau_b + 1e-9, 0.002)
    r0 = occ.radii[0][:, None]
    for _ in range(8):
        start = occ.centers[0] + rng.uniform(-1, 1, (13, 3)) * (r0 / np.sqrt(3))
        vel = rng.normal(size=(13, 3))
        vel *= (v * rng.uniform(0.5, 1.0, (13, 1))) / np.linalg.norm(vel, axis=1, keepdims=True)
        assert _escapes(occ, caps, start, vel, times, rng) == 0.0
    # too fast: every joint leaves its ball radially (away from the body centre) at 1.3 v
    out = occ.centers[0] - occ.centers[0].mean(axis=0)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    assert _escapes(occ, caps, occ.centers[0] + r0 * out, 1.3 * v * out, times, rng) > 0.0


def test_workspace_parsing_refuses_bad_specs():
    caps = parse_workspace(["0 0 0 0 0 1 0.2", "1 1 1 2 2 2 0.1"])
    assert caps.a.shape == (2, 3) and caps.r.tolist() == [0.2, 0.1]
    for bad in (["0 0 0 0 0 1"], ["a b c d e f g"], [], ["0 0 0 0 0 1 -0.1"]):
        with pytest.raises(ValueError):
            parse_workspace(bad)
