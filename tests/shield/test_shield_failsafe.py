"""The failsafe cycle: certified clearances, candidate choice, either-model rule, degraded inputs."""
from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from services.shield.braking import PathState
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.decision import decide_verified
from services.shield.failsafe import REPORT_BAND_M, Failsafe, TrackedHuman
from services.shield.robot import SimulatedRobot
from services.shield.separation import HumanSet
from shared.capsules import segment_segment_distance
from tests.shield.factory import person_occupancy, stream

CFG = ShieldSettings()
CELL = build_cell(CFG)
FS = CELL.failsafe
MOVING = PathState(1.0, 1.0, 0.0)  # full speed on the ready -> pick segment


def human(x, age=0.1, v=2.0, **kw):
    return TrackedHuman(HumanSet.from_occupancy(person_occupancy(x, stamp=time.time(), **kw)), age, v)


def pair_clearances(robot, tube):
    """Brute-force oracle: exact capsule clearance of every robot link and human part [C, K, L, N]."""
    (ra, rb, rr), k = robot, robot[2].shape[1]
    ha, hb, hr = (t[:k] for t in tube)
    d = segment_segment_distance(ra[:, :, :, None], rb[:, :, :, None], ha[None, :, None], hb[None, :, None])
    return d - rr[..., None] - hr[None, :, None]


@pytest.mark.parametrize("x", [0.6, 0.9, 1.2, 1.6, 2.5])
def test_certified_clearance_agrees_with_exact_distances(x):
    """Oracle: exact segment distances of every robot-human pair of every interval."""
    plans = [FS.candidate(MOVING, lv) for lv in (1.0, 0.5, 0.0)]
    (ra, rb, rr), mask = FS.robot_tubes(plans)
    tube = FS.human_tube([human(x)], mask.shape[1])
    exact = pair_clearances((ra, rb, rr), tube).min(axis=(2, 3))
    m = FS.margin_m
    for report in (False, True):
        got = FS.clearances((ra, rb, rr), tube, report)
        assert ((got > m) == (exact > m))[mask].all()
        assert (got[mask][got[mask] > m] <= exact[mask][got[mask] > m] + 1e-9).all()  # passes are lower bounds
    # report: a passing candidate gives its exact minimum when within the report band
    got = FS.clearances((ra, rb, rr), tube, True)
    for c in range(len(plans)):
        e = exact[c][mask[c]]
        if (e > m).all():  # passing: a lower bound, exact within the band
            assert got[c][mask[c]].min() <= e.min() + 1e-9
        if (e > m).all() and e.min() <= m + REPORT_BAND_M:
            assert got[c][mask[c]].min() == pytest.approx(exact[c][mask[c]].min(), abs=1e-9)


@settings(max_examples=40, deadline=None)
@example(x1=1.0, y1=0.0, x2=1.5, y2=0.0, alt=False, report=[False, False, False, False, True], margin=0.0)
@given(x1=st.floats(0.3, 2.5), y1=st.floats(-1.0, 1.0), x2=st.floats(0.3, 2.5), y2=st.floats(-1.0, 1.0),
       alt=st.booleans(), report=st.lists(st.booleans(), min_size=5, max_size=5),
       margin=st.sampled_from([0.0, 0.05, 0.2]))
def test_slice_clearances_of_several_people_agree_with_exact_distances(x1, y1, x2, y2, alt, report, margin):
    """Oracle for the multi-slice broad phase (two persons, one optionally with a second model, report
    flags per candidate): per real interval and slice, the verdict equals the exact one, a pass is a
    lower bound, a fail an upper bound, and a reported candidate's slice minimum is exact within the band."""
    fs = Failsafe(FS.path, FS.lim, FS.cycle_s, FS.interval_s, FS.levels, FS.alpha, margin)
    state = PathState(1.0, 0.8, 0.3)
    plans = [p for p in (fs.candidate(state, lv) for lv in fs.levels) if p.end > 0.0][:5]
    robot, mask = fs.robot_tubes(plans)
    a = human(x1, y=y1)
    b = human(x2, y=y2, human="h1")
    if alt:
        b = TrackedHuman(b.set, b.age, b.v, alt=HumanSet.from_occupancy(person_occupancy(x2 - 0.1, y2, stamp=time.time(),
                                                                                          r_meas=0.01)))
    tube, starts, people = fs._human_slices([a, b], mask.shape[1])
    rep = np.array(report[:len(plans)])
    got, doomed = fs.slice_clearances(robot, tube, starts, rep, people, mask)
    exact = np.minimum.reduceat(pair_clearances(robot, tube).min(axis=2), starts, axis=2)  # [C, K, S]
    for c in range(len(plans)):
        if doomed[c] and not rep[c]:
            continue  # verdict already certain: values need not be exact (the cycle never uses them)
        g, e = got[c][mask[c]], exact[c][mask[c]]
        assert ((g > margin) == (e > margin)).all()
        assert (g[g > margin] <= e[g > margin] + 1e-9).all()  # passes: lower bounds
        assert (g[g <= margin] >= e[g <= margin] - 1e-9).all()  # fails: upper bounds
        if rep[c]:
            for si in range(len(starts)):
                if (e[:, si] > margin).all() and e[:, si].min() <= margin + REPORT_BAND_M:
                    assert g[:, si].min() == pytest.approx(e[:, si].min(), abs=1e-9)
    per = np.stack([exact[..., i] if j is None else np.maximum(exact[..., i], exact[..., j]) for i, j in people], -1)
    certain_fail = (np.where(mask[..., None], per, np.inf) <= margin).any(axis=(1, 2))
    assert (doomed <= certain_fail).all()  # doomed only when some person certainly fails


@pytest.mark.parametrize("x", [0.5, 0.8, 1.1, 1.4, 2.0])
@pytest.mark.parametrize("alt_r", [None, 0.005, 0.6])
def test_cycle_choice_agrees_with_exact_distances(x, alt_r):
    """Oracle for the batched cycle (early exit of doomed candidates, either-model rule): the chosen
    candidate is the first whose every real interval has exact clearance > margin to at least one
    model of the person."""
    h = human(x)
    if alt_r is not None:
        alt = HumanSet.from_occupancy(person_occupancy(x - 0.2, stamp=time.time(), r_meas=alt_r))
        h = TrackedHuman(h.set, h.age, h.v, alt=alt)
    state = PathState(1.0, 0.7, 0.5)
    plans = [FS.candidate(state, lv) for lv in FS.levels]
    robot, mask = FS.robot_tubes(plans)

    def exact(hs):
        return pair_clearances(robot, FS.human_tube([TrackedHuman(hs, h.age, h.v)], mask.shape[1])).min(axis=(2, 3))

    c = exact(h.set) if h.alt is None else np.maximum(exact(h.set), exact(h.alt))
    ok = np.where(mask, c > FS.margin_m, True).all(axis=1)
    r = FS.cycle(state, [h])
    want = [lv for lv, o in zip(FS.levels, ok) if o]
    assert (r.plan is not None) == bool(want)
    if want:
        assert r.level == want[0]


def test_fastest_verified_candidate_wins():
    far = FS.cycle(MOVING, [human(3.5)])
    assert far.plan is not None and far.level == 1.0 and far.checked == len(FS.levels)  # one batch
    near = FS.cycle(MOVING, [human(0.5)])
    assert near.plan is None and near.level == 0.0  # nothing verified: keep the last plan
    # at half speed, distances where speeding up fails but holding or slowing (shorter braking)
    # passes: the chosen level falls with the distance, through the intermediate levels
    half = PathState(1.0, 0.5, 0.0)
    levels = [FS.cycle(half, [human(x)]).level for x in np.arange(2.5, 0.5, -0.02)]
    assert {1.0, 0.5, 0.25, 0.0} <= set(levels)
    assert all(a >= b for a, b in zip(levels, levels[1:]))


def test_at_rest_needs_no_verification():
    r = FS.cycle(PathState(1.0, 0.0, 0.0), [human(0.3)], max_level=0.0)
    assert r.plan is not None and r.plan.end == 0.0


def test_either_model_rule():
    """A person is missed if the robot misses either of their two sets."""
    small = HumanSet.from_occupancy(person_occupancy(3.5, stamp=time.time()))
    huge = HumanSet.from_occupancy(person_occupancy(3.5, stamp=time.time(), r_meas=3.0))
    assert FS.cycle(MOVING, [TrackedHuman(huge, 0.1, 2.0)]).plan is None
    assert FS.cycle(MOVING, [TrackedHuman(huge, 0.1, 2.0, alt=small)]).level == 1.0
    assert FS.cycle(MOVING, [TrackedHuman(small, 0.1, 2.0, alt=huge)]).level == 1.0


def test_unverified_cycle_keeps_braking_on_the_last_verified_plan():
    """T5 via the decision: verified at full speed, then the person is suddenly near: no new plan;
    the robot continues the last one and is at rest by its end without any further command."""
    robot = SimulatedRobot(CELL.path, s0=1.0)
    now = time.time()
    v, res = decide_verified([stream(person_occupancy(3.5, stamp=now - 0.05), t_rx_mono=10.0)], now, 10.0, True,
                             FS, robot.path_state(), CFG)
    assert v.state != "STOP" and res.plan is not None
    robot.execute(res.plan)
    for _ in range(40):  # 0.4 s: up to full speed (A = 4 /s^2)
        robot.step(CFG.cycle_s)
        v, res = decide_verified([stream(person_occupancy(3.5, stamp=now - 0.05), t_rx_mono=10.0)], now, 10.0, True,
                                 FS, robot.path_state(), CFG)
        robot.execute(res.plan)
    assert robot.path_state().sd == pytest.approx(1.0, abs=1e-6)
    last = robot.plan
    v, res = decide_verified([stream(person_occupancy(0.4, stamp=now - 0.05), t_rx_mono=10.0)], now, 10.0, True,
                             FS, robot.path_state(), CFG)
    assert v.state == "STOP" and res.plan is None and robot.plan is last
    robot.step(last.end + 0.1)
    assert robot.path_state().sd == 0.0


def test_untrusted_inputs_stop_and_worst_case_policy_never_continues():
    now = time.time()
    stale = stream(person_occupancy(3.5, stamp=now - CFG.max_data_age_s - 0.05), t_rx_mono=10.0)
    v, res = decide_verified([stale], now, 10.0, True, FS, MOVING, CFG)
    assert v.state == "STOP" and v.reason == "stale" and res is None
    v, res = decide_verified([], now, 10.0, True, FS, MOVING, CFG)
    assert v.state == "STOP" and v.reason == "no_data"
    fresh = stream(person_occupancy(3.5, stamp=now - 0.05), t_rx_mono=10.0)
    v, _ = decide_verified([fresh], now, 10.0, False, FS, MOVING, CFG)
    assert v.state == "STOP" and v.reason == "producer_lost"
    wc = ShieldSettings(degraded_policy="worst_case")
    # stale but the person was far: the worst-case set from the last pose still allows SLOW, never CONTINUE
    v, res = decide_verified([stale], now, 10.0, True, FS, MOVING, wc)
    assert v.state == "SLOW" and res.plan is not None and res.level <= wc.slow_override
    # ... and once it has grown to the robot, STOP
    old = stream(person_occupancy(2.0, stamp=now - 1.5), t_rx_mono=10.0)
    v, _ = decide_verified([old], now, 10.0, True, FS, MOVING, wc)
    assert v.state == "STOP"
    # OOD without fallback sets is not a valid pose to grow from: STOP in either policy
    ood = stream(person_occupancy(3.5, stamp=now - 0.05, ood=True), t_rx_mono=10.0)
    assert decide_verified([ood], now, 10.0, True, FS, MOVING, wc)[0].state == "STOP"
    # ... nor once it has gone quiet: what a message says is checked before how old it is
    quiet = stream(person_occupancy(3.5, stamp=now - 0.05, ood=True), t_rx_mono=10.0 - wc.watchdog_s - 0.01)
    v, _ = decide_verified([quiet], now, 10.0, True, FS, MOVING, wc)
    assert v.state == "STOP" and v.reason == "ood"
    # a person whose key only carried invalid messages has no pose to grow from: STOP, whoever else is clear
    only_rejected = stream(None, t_rx_mono=0.0, reject_mono=10.0 - 0.01, human="h1")
    v, res = decide_verified([fresh, only_rejected], now, 10.0, True, FS, MOVING, wc)
    assert v.state == "STOP" and v.reason == "rejected" and v.human == "h1" and res is None
    # fallback sets are used but capped at SLOW
    fb = stream(person_occupancy(3.5, stamp=now - 0.05, ood=True, fallback=True), t_rx_mono=10.0)
    v, res = decide_verified([fb], now, 10.0, True, FS, MOVING, CFG)
    assert v.state == "SLOW" and res.level <= CFG.slow_override


def test_speed_levels_below_full_speed_never_say_continue():
    """A robot capped below full speed (no level 1) runs an empty cell at its top level as SLOW: a CONTINUE
    command must carry override 1, so saying CONTINUE there once made the command unbuildable."""
    from services.shield.inputs import RosterState
    from services.shield.service import PandaMode, make_command
    from shared import keys
    from shared.codec import decode, encode
    from shared.inbox import Received
    from shared.messages import Roster, ShieldCommand

    cfg = ShieldSettings(speed_levels=["0.8", "0.4", "0"])
    mode = PandaMode(cfg)
    now = time.time()
    empty = Roster(seq=1, stamp=now - 0.02, humans=[], unaccounted=0, source="test")
    for _ in range(5):
        tick = mode.tick([], now, 10.0, True, cfg.cycle_s, RosterState(Received(keys.OCCUPANCY_ROSTER, empty, now, 10.0), None))
        cmd = decode(ShieldCommand, encode(make_command(cfg, 1, now, tick)))
        assert cmd.state == "SLOW" and cmd.speed_override == pytest.approx(0.8)


def test_panda_mode_command_carries_the_verified_plan_to_standstill():
    from services.shield.service import PandaMode, make_command, make_status
    from shared.codec import decode, encode
    from shared.messages import ShieldCommand, ShieldStatus
    from shared.metrics import CycleTimer

    mode = PandaMode(CFG)
    now = time.time()
    for _ in range(30):
        tick = mode.tick([stream(person_occupancy(3.5, stamp=now - 0.05), t_rx_mono=10.0)], now, 10.0, True, CFG.cycle_s)
    cmd = decode(ShieldCommand, encode(make_command(CFG, 1, now, tick)))
    assert cmd.state == "CONTINUE" and cmd.speed_override == 1.0
    assert cmd.plan_q.shape == (cmd.plan_t.shape[0], 7) and (np.diff(cmd.plan_t) > 0).all()
    assert np.allclose(cmd.plan_q[-1], cmd.plan_q[-2], atol=1e-9)  # ends at rest
    st = decode(ShieldStatus, encode(make_status(CFG, 1, now, tick, CycleTimer(0.01), {}, ["h0"], 0.8)))
    assert st.link_a.shape == (7, 3) and st.sp_iso_m > 0.5 and st.min_separation_m > 0
    near = mode.tick([stream(person_occupancy(0.4, stamp=now - 0.05), t_rx_mono=10.0)], now, 10.0, True, CFG.cycle_s)
    cmd = decode(ShieldCommand, encode(make_command(CFG, 2, now, near)))
    assert cmd.state == "STOP" and cmd.speed_override == 0.0 and cmd.plan_t.size > 1  # still braking on it


def test_status_reports_the_advisory_flags_of_the_occupancy_it_uses():
    """An occupancy flagged 'aci_drift' by the motion service's monitor shows in the shield status;
    'input_missing' is not advisory (the decision stops on it) and is not repeated there."""
    from services.shield.service import PandaMode, advisory_flags, make_status
    from shared import keys
    from shared.codec import decode, encode
    from shared.messages import ShieldStatus
    from shared.metrics import CycleTimer

    now = time.time()
    drift = person_occupancy(3.5, stamp=now - 0.05).model_copy(update={"flags": [keys.ACI_DRIFT]})
    gone = person_occupancy(4.0, stamp=now - 0.05, human="h1").model_copy(update={"flags": [keys.INPUT_MISSING]})
    streams = [stream(drift, t_rx_mono=10.0), stream(gone, t_rx_mono=10.0), stream(None, t_rx_mono=10.0, human="h2")]
    assert advisory_flags(streams) == [keys.ACI_DRIFT]
    assert advisory_flags(streams[1:]) == []
    tick = PandaMode(CFG).tick(streams[:1], now, 10.0, True, CFG.cycle_s)
    st = decode(ShieldStatus, encode(make_status(CFG, 1, now, tick, CycleTimer(0.01), {}, ["h0"], 0.8,
                                                 advisory_flags(streams))))
    assert st.flags == [keys.ACI_DRIFT]


@settings(max_examples=40, deadline=None)
@given(x=st.floats(0.0, 30.0), extra_age=st.floats(1e-3, 5.0), policy=st.sampled_from(["stop", "worst_case"]),
       ood=st.booleans(), fallback=st.booleans(), silent=st.booleans())
def test_stale_or_silent_never_continue_in_panda_mode(x, extra_age, policy, ood, fallback, silent):
    cfg = ShieldSettings(degraded_policy=policy)
    now = time.time()
    if silent:  # fresh stamp, but nothing arrived for longer than the watchdog
        s = stream(person_occupancy(x, stamp=now - 0.05, ood=ood, fallback=fallback), t_rx_mono=10.0 - cfg.watchdog_s - extra_age)
    else:
        s = stream(person_occupancy(x, stamp=now - cfg.max_data_age_s - extra_age, ood=ood, fallback=fallback), t_rx_mono=10.0)
    v, _ = decide_verified([s], now, 10.0, True, FS, MOVING, cfg)
    assert v.state != "CONTINUE"
