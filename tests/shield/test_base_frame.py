"""The robot base pose: parsing, the rigid motion, and that the shield's decisions follow the robot, not the world."""
from __future__ import annotations

import time

import numpy as np
import pytest
from pydantic import ValidationError

from services.shield.braking import PathState
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.decision import decide, decide_verified
from services.shield.service import Tick, make_status
from services.shield.workspace import RobotCapsules, parse_workspace
from shared.base_pose import parse_base_pose, rotation_rpy
from shared.messages import Occupancy
from shared.metrics import CycleTimer
from tests.shield.factory import person_occupancy, stream

# A base 1.5 m along world x and 0.4 m along y, turned 90 deg about z (its x axis along world y).
BASE = "1.5 0.4 0.0 0 0 1.5707963267948966"


def moved(occ: Occupancy, spec: str) -> Occupancy:
    """The same person expressed in the world when the world is moved so that its old origin sits at ``spec``:
    every centre p -> R p + t (what a camera calibration with another world frame would report)."""
    pose = parse_base_pose(spec)
    return occ.model_copy(update={"centers": pose.to_world(occ.centers)})


def test_rpy_matches_axis_rotations_and_round_trips():
    from scipy.spatial.transform import Rotation  # independent oracle (extrinsic x-y-z = URDF rpy)

    ex, ey, ez = np.eye(3)
    np.testing.assert_allclose(rotation_rpy(0, 0, np.pi / 2) @ ex, ey, atol=1e-12)  # yaw: x -> y
    np.testing.assert_allclose(rotation_rpy(0, np.pi / 2, 0) @ ez, ex, atol=1e-12)  # pitch: z -> x
    np.testing.assert_allclose(rotation_rpy(np.pi / 2, 0, 0) @ ey, ez, atol=1e-12)  # roll: y -> z
    r, p, y = 0.3, -0.7, 2.1
    for angles in ([r, p, y], *np.random.default_rng(1).uniform(-4, 4, (20, 3))):
        np.testing.assert_allclose(rotation_rpy(*angles), Rotation.from_euler("xyz", angles).as_matrix(), atol=1e-12)
    pose = parse_base_pose(f"0.1 -2 0.5 {r} {p} {y}")
    pts = np.random.default_rng(0).normal(size=(4, 5, 3))
    np.testing.assert_allclose(pose.to_base(pose.to_world(pts)), pts, atol=1e-12)
    yaw90 = parse_base_pose(BASE)
    np.testing.assert_allclose(yaw90.to_world(np.array([1.0, 0.0, 0.0])), [1.5, 1.4, 0.0], atol=1e-12)
    np.testing.assert_allclose(yaw90.to_base(np.array([1.5, 0.4, 2.0])), [0.0, 0.0, 2.0], atol=1e-12)
    assert parse_base_pose("0 0 0 0 0 0").is_identity and not yaw90.is_identity


@pytest.mark.parametrize("spec, why", [("1 2 3", "has 3 numbers"), ("1 2 3 0 0 x", "is not 6 numbers"),
                                       ("0 0 nan 0 0 0", "must be finite")])
def test_malformed_base_pose_is_refused_at_start(spec, why):
    with pytest.raises(ValidationError, match=why):
        ShieldSettings(robot_base=spec)


def test_workspace_decision_follows_the_robot_base():
    """Moving person and robot base by the same rigid motion leaves the verdict and clearance unchanged;
    moving only the base changes them (the person is 0.6 m from the moved base, 2.5 m from the world origin)."""
    envelope = parse_workspace(["0 0 0 0 0 0.9 0.25"])
    now = time.time()
    occ = person_occupancy(2.5, stamp=now - 0.02)
    at_origin, _ = decide([stream(occ, t_rx_mono=100.0)], now, 100.0, True, envelope, ShieldSettings())
    cfg = ShieldSettings(robot_base=BASE)
    same, _ = decide([stream(moved(occ, BASE), t_rx_mono=100.0)], now, 100.0, True, envelope, cfg)
    assert at_origin.state == same.state == "CONTINUE"
    assert same.clearance_m == pytest.approx(at_origin.clearance_m, abs=1e-9)
    near = person_occupancy(1.5 + 0.6, 0.4, stamp=now - 0.02)  # world x: 0.6 m in front of the moved base
    ignored, _ = decide([stream(near, t_rx_mono=100.0)], now, 100.0, True, envelope, ShieldSettings())
    placed, _ = decide([stream(near, t_rx_mono=100.0)], now, 100.0, True, envelope, cfg)
    assert ignored.state == "CONTINUE" and placed.state == "STOP"
    assert placed.clearance_m < 0.1 < ignored.clearance_m


def test_failsafe_verification_follows_the_robot_base():
    """The Panda's verified speed is the same for a person and base moved together, and drops when a person
    stands at the moved base."""
    cfg0, cfg = ShieldSettings(), ShieldSettings(robot_base=BASE)
    fs = build_cell(cfg0).failsafe
    state = PathState(1.0, 1.0, 0.0)
    now = time.time()

    def verify(occ, c):
        v, res = decide_verified([stream(occ, t_rx_mono=100.0)], now, 100.0, True, fs, state, c)
        return v, res.clearance_m

    occ = person_occupancy(1.2, stamp=now - 0.02)
    (v0, c0), (v1, c1) = verify(occ, cfg0), verify(moved(occ, BASE), cfg)
    assert v0.state == v1.state and c1 == pytest.approx(c0, abs=1e-9)
    far_from_world_origin = person_occupancy(1.5 + 0.5, 0.4, stamp=now - 0.02)
    assert verify(far_from_world_origin, cfg0)[0].state == "CONTINUE"
    assert verify(far_from_world_origin, cfg)[0].state != "CONTINUE"


def test_status_reports_robot_capsules_in_the_world_frame():
    caps = RobotCapsules(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.5]]), np.array([0.1]))
    tick = Tick(decide([], time.time(), 0.0, True, caps, ShieldSettings())[0], 0.0, np.zeros(0), np.zeros((0, 0)), caps)
    st = make_status(ShieldSettings(robot_base=BASE), 0, time.time(), tick, CycleTimer(0.01), {}, [], 0.5)
    np.testing.assert_allclose(st.link_a, [[1.5, 0.4, 0.0]], atol=1e-12)
    np.testing.assert_allclose(st.link_b, [[1.5, 1.4, 0.5]], atol=1e-12)
    np.testing.assert_allclose(st.link_r, [0.1])


def test_base_pose_from_env_and_flag(monkeypatch):
    from shared.service import parse
    monkeypatch.setenv("HRC_SHIELD_ROBOT_BASE", BASE)
    cfg, _, _ = parse("shield", ShieldSettings, [])
    np.testing.assert_allclose(cfg.base_pose().origin, [1.5, 0.4, 0.0])
    cfg, _, _ = parse("shield", ShieldSettings, ["--robot-base=-1 0.5 0 0 0 3.0"])  # '=': a leading minus
    np.testing.assert_allclose(cfg.base_pose().origin, [-1.0, 0.5, 0.0])
    np.testing.assert_allclose(cfg.base_pose().rotation, rotation_rpy(0, 0, 3.0))
