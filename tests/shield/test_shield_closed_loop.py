"""Closed loop (shield.md T6): a person walking at the robot, 25 Hz ISO sets with 80 ms latency, the
failsafe cycle at 10 ms and the simulated Panda. Ground truth checked every 2 ms: contact only with
a robot at rest. A shield that assumes a too-low human speed must produce a contact (not vacuous)."""
from __future__ import annotations

import time

import numpy as np

from services.shield import panda
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.decision import decide_verified
from services.shield.inputs import StreamState
from services.shield.robot import SimulatedRobot
from shared import keys
from shared.body import PART_EXTRA, part_segments
from shared.capsules import pairwise_capsule_clearance
from shared.inbox import Received
from tests.shield.factory import STANDING, person_occupancy

CAM_DT, LATENCY = 0.04, 0.08


def truth(t: float, speed: float, x0: float = 2.5, x_end: float = 0.35) -> np.ndarray:
    x = max(x0 - speed * t, x_end)
    return STANDING + np.array([x, 0.05, 0.0])


def run(walk_speed: float, v_shield: float, duration: float = 2.5, latency: float = LATENCY, **settings) -> dict:
    cfg = ShieldSettings(v_human=v_shield, **settings)
    cell = build_cell(cfg)
    robot = SimulatedRobot(cell.path, s0=1.0)
    t0 = time.time() - 100.0
    key = keys.occupancy("h0")
    latest, pending, next_cap = None, [], 0.0
    contacts, moving_steps, states = 0, 0, set()
    for i in range(int(duration / cfg.cycle_s)):
        t = i * cfg.cycle_s
        while next_cap <= t + 1e-9:
            pose = truth(next_cap, walk_speed)
            occ = person_occupancy(0.0, stamp=t0 + next_cap, v_max=v_shield, r_meas=0.02)
            occ = occ.model_copy(update={"centers": occ.centers + (pose - STANDING)[None]})
            pending.append((next_cap + latency, occ))
            next_cap += CAM_DT
        while pending and pending[0][0] <= t + 1e-9:
            arr, occ = pending.pop(0)
            latest = Received(key, occ, t0 + arr, arr)
        streams = [StreamState(key, "h0", latest, None)] if latest else []
        verdict, res = decide_verified(streams, t0 + t, t, True, cell.failsafe, robot.path_state(), cfg)
        states.add(verdict.state)
        if res is not None and res.plan is not None:
            robot.execute(res.plan)
        for k in range(1, 6):
            q, dq = robot.plan.joints(np.array([robot.t + 0.002 * k]))
            ha, hb = part_segments(truth(t + 0.002 * k, walk_speed))
            ra, rb, rr = panda.link_capsules(q)
            c = pairwise_capsule_clearance(ra[0], rb[0], rr - panda.SECURE_RADIUS, ha, hb, PART_EXTRA).min()
            moving = np.abs(dq[0]).max() > 1e-4
            moving_steps += moving
            contacts += bool(c < 0 and moving)
        robot.step(cfg.cycle_s)
    return {"contacts": contacts, "moving_steps": moving_steps, "states": states}


def test_walking_person_never_touches_a_moving_robot():
    r = run(walk_speed=1.6, v_shield=2.0)
    assert r["moving_steps"] > 100, "the robot must work while the person is far"
    assert "STOP" in r["states"] and "CONTINUE" in r["states"]
    assert r["contacts"] == 0


def test_too_small_sets_are_caught_by_the_check():
    """Same walk, but the shield believes people move at 0.1 m/s and accepts 0.39 s old data: its
    sets lag the person by ~0.6 m, and the ground-truth check sees the moving robot touch them (0.39 s:
    with the clock skew tolerated the data must stay inside the sets' 0.4 s horizon)."""
    r = run(walk_speed=1.6, v_shield=0.1, latency=0.39, max_data_age_s=0.6)
    assert r["contacts"] > 0
