"""Robot model, braking model, swept capsules and the executor (issue 7 items 1-2; shield.md T3-T5)."""
from __future__ import annotations

import numpy as np
import pytest

from services.shield import panda
from services.shield.braking import PathState, advance, brake_phases, sample, sample_knots_batch, step_phases
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.robot import ControllerAdapter, Plan, SimulatedRobot
from shared.capsules import point_segment_distance

CELL = build_cell(ShieldSettings())
FS, LIM, PATH, SL = CELL.failsafe, CELL.limits, CELL.path, CELL.scaling


def test_forward_kinematics_known_poses():
    """q = 0: flange at (0.088, 0, 0.926) (Franka's zero pose: 0.333 + 0.316 + 0.384 - 0.107);
    the 'ready' pose puts the flange at about (0.307, 0, 0.590)."""
    p = panda.chain_points(np.zeros(7))[0]
    assert np.allclose(p[8], [0.088, 0.0, 0.926], atol=1e-9)
    ready = np.array([0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])
    assert np.allclose(panda.chain_points(ready)[0, 8], [0.3069, 0.0, 0.5903], atol=2e-4)
    # rigid links: the distance between consecutive chain points does not depend on q
    rng = np.random.default_rng(0)
    q = rng.uniform(panda.Q_MIN, panda.Q_MAX, (50, 7))
    d = np.linalg.norm(np.diff(panda.chain_points(q), axis=1), axis=-1)
    assert np.allclose(d, d[0], atol=1e-12)


def _dh_matrix(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """Textbook modified DH transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d) (oracle)."""
    rx = np.eye(4)
    rx[1:3, 1:3] = [[np.cos(alpha), -np.sin(alpha)], [np.sin(alpha), np.cos(alpha)]]
    tx = np.eye(4)
    tx[0, 3] = a
    rz = np.eye(4)
    rz[:2, :2] = [[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]
    tz = np.eye(4)
    tz[2, 3] = d
    return rx @ tx @ rz @ tz


def test_forward_kinematics_equals_the_product_of_dh_matrices():
    """The column recurrence of panda._chain against the plain 4x4 product, frame by frame."""
    rng = np.random.default_rng(1)
    q = rng.uniform(panda.Q_MIN, panda.Q_MAX, (20, 7))
    frames = panda.forward_kinematics(q)
    tcp = np.eye(4)
    tcp[2, 3] = panda.TCP_OFFSET
    for n in range(q.shape[0]):
        cur = np.eye(4)
        want = [cur]
        for i in range(8):
            cur = cur @ _dh_matrix(*panda.DH[i], q[n, i] if i < panda.DOF else 0.0)
            want.append(cur)
        want.append(cur @ tcp)
        np.testing.assert_allclose(frames[n], np.stack(want), atol=1e-12)
    np.testing.assert_allclose(panda.chain_points(q), frames[:, :, :3, 3], atol=0)


def random_states(rng, n):
    out = []
    while len(out) < n:
        sd = rng.uniform(0, 1)
        sdd = rng.uniform(-SL.A, SL.A)
        if sdd < 0 and sd < sdd * sdd / (2 * SL.J):
            continue  # infeasible: cannot be reached by our own profiles
        out.append(PathState(rng.uniform(0, PATH.period), sd, sdd))
    return out


def finite_difference_derivatives(plan: Plan, h=2e-4):
    t = np.arange(0.0, plan.end + 0.05, h)
    q, _ = plan.joints(t)
    dq = np.diff(q, axis=0) / h
    ddq = np.diff(dq, axis=0) / h
    dddq = np.diff(ddq, axis=0) / h
    return q, dq, ddq, dddq


@pytest.mark.parametrize("level", [0.0, 0.5, 1.0])
def test_plans_respect_joint_limits_and_end_at_rest(level):
    rng = np.random.default_rng(int(level * 10))
    for st in random_states(rng, 6):
        plan = FS.candidate(st, level)
        q, dq, ddq, dddq = finite_difference_derivatives(plan)
        assert (np.abs(dq) <= LIM.v * 1.001 + 1e-9).all()
        assert (np.abs(ddq) <= LIM.a * 1.01 + 1e-6).all()
        # FD of a jerk step spreads it over neighbours; the max is still the bound
        assert (np.abs(dddq) <= LIM.j * 1.01 + 1e-3).all()
        assert (q >= panda.Q_MIN - 1e-9).all() and (q <= panda.Q_MAX + 1e-9).all()
        end = plan.state(plan.end + 0.01)
        assert end.sd == 0.0 and end.sdd == 0.0


def test_batch_sampling_equals_per_plan_sampling():
    """The failsafe samples all candidates at once; each row must equal that plan's own samples,
    at knots, between them, at the end and past it (padded rows hold the final state at rest)."""
    rng = np.random.default_rng(7)
    plans = [FS.candidate(st, lv) for st in random_states(rng, 3) for lv in (1.0, 0.5, 0.0)]
    plans = [p for p in plans if p.end > 0.0]
    t = np.stack([np.sort(np.concatenate([rng.choice(p.knots[0], 5), rng.uniform(0, p.end, 15), [p.end, p.end + 0.3]]))
                  for p in plans])
    got = sample_knots_batch([p.knots for p in plans], t)
    for i, p in enumerate(plans):
        want = p.sample(t[i])
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g[i], w)


def test_braking_is_time_optimal_for_the_scaling_limits():
    """From full speed at zero acceleration the stop takes 1/A + A/J (sddot ramps to -A at full
    jerk, holds, ramps back): the shortest time for |sddot| <= A, |sdddot| <= J."""
    ph = brake_phases(1.0, 0.0, SL)
    assert sum(d for d, _ in ph) == pytest.approx(1.0 / SL.A + SL.A / SL.J, rel=1e-9)
    st = PathState(0.0, 1.0, 0.0)
    for d, j in ph:
        st = advance(st, d, j)
    assert abs(st.sd) < 1e-9 and abs(st.sdd) < 1e-9


def test_step_reaches_target_without_exceeding_limits():
    ph = step_phases(PathState(0, 0, 0), 1.0, 1.0, SL)
    s, sd, sdd = sample(PathState(0, 0, 0), ph, np.arange(0, 1.0, 1e-3))
    # landing is exact at substep ends; inside a 1 ms substep sdot may exceed it by ~J h^2 / 100,
    # far inside the 2 % speed margin of the nominal path (cell.NOMINAL_SPEED_FRACTION)
    assert sd.max() <= 1.0 + 1e-4 and np.abs(sdd).max() <= SL.A + 1e-9
    assert sd[-1] == pytest.approx(1.0, abs=1e-6)


def test_swept_capsules_contain_the_links_at_every_millisecond():
    """T3: FK of the plan at 1 ms lies inside the interval's swept capsules; alpha bounds the
    finite-difference acceleration of every chain point."""
    rng = np.random.default_rng(5)
    for st in random_states(rng, 4):
        for level in (1.0, 0.0):
            plan = FS.candidate(st, level)
            ca, cb, r = FS.robot_tube(plan)
            ends = FS.interval_ends(plan.end)
            for k in range(len(ends) - 1):
                t = np.linspace(ends[k], ends[k + 1], 21)
                q, _ = plan.joints(t)
                p = panda.chain_points(q)
                for pts in (p[:, panda.LINK_A], p[:, panda.LINK_B]):
                    d = point_segment_distance(pts, ca[k][None], cb[k][None])  # [21, L]
                    assert (d + panda.LINK_R[None] <= r[k][None] + 1e-9).all()
            h = 1e-3
            q, _ = plan.joints(np.arange(0, plan.end, h))
            acc = np.diff(panda.chain_points(q), 2, axis=0) / h**2
            assert np.linalg.norm(acc, axis=-1).max() <= FS.alpha


def test_simulated_robot_brakes_alone_without_new_plans():
    """T5: after one plan the executor needs no further command to end at rest on that plan."""
    robot = SimulatedRobot(PATH)
    plan = FS.candidate(PathState(1.0, 1.0, 0.0), 1.0)
    robot.execute(plan)
    for _ in range(100):  # 1 s, far beyond the plan's end
        robot.step(0.01)
    q_end, dq_end = robot.joints()
    assert np.allclose(dq_end, 0.0) and robot.path_state().sd == 0.0
    q_plan_end, _ = plan.joints(np.array([plan.end]))
    assert np.allclose(q_end, q_plan_end[0])


def test_controller_adapter_streams_the_plan_and_holds_at_rest():
    sent: list[np.ndarray] = []
    adapter = ControllerAdapter(PATH, send=lambda q, dq: sent.append(q.copy()),
                                read=lambda: (sent[-1], np.zeros(7)), period_s=1e-3)
    plan = FS.candidate(PathState(2.0, 0.8, 0.0), 1.0)
    adapter.execute(plan)
    for _ in range(40):
        adapter.step(0.01)
    assert len(sent) == 400  # one setpoint per controller period
    q, _ = plan.joints(np.arange(1, 401) * 1e-3)
    assert np.allclose(np.array(sent), q)
    assert np.allclose(sent[-1], sent[-50])  # plan ended: holding still
    assert adapter.path_state().sd == 0.0
