"""Simulated scene: determinism, the joint speed cap, rigid bones, scripted semantics."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from services.camera.simulation import SCENARIOS, Scene
from services.camera.simulation import build_scene as _build
from services.camera.simulation.human import BONE_INDEX
from services.camera.simulation.scenario import TABLE_EDGE_M, TABLE_STEP_IN_M
from shared.joints import JOINT_INDEX as J


@functools.lru_cache(maxsize=None)
def build_scene(name: str, seed: int, ids: tuple[str, ...] | None = None) -> Scene:
    """Scenes are immutable: build each (name, seed) once per test run (compiling costs ~0.3 s)."""
    return _build(name, seed, list(ids) if ids else None)


def sample(motion, dt: float, t_end: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    ts = np.arange(0.0, motion.period if t_end is None else t_end, dt)
    return ts, np.stack([motion.pose_at(float(t)) for t in ts])


@pytest.fixture(scope="module")
def default_scene() -> Scene:
    return build_scene("approach_reach", 7)


def test_same_seed_same_motion_other_seed_other_motion(default_scene) -> None:
    again = _build("approach_reach", seed=7).humans[0].motion  # a fresh build, not the cached one
    other = build_scene("approach_reach", 8).humans[0].motion
    m = default_scene.humans[0].motion
    for t in (0.0, 1.3, 4.44, 9.9, 123.4):
        np.testing.assert_array_equal(m.pose_at(t), again.pose_at(t))
    assert max(np.abs(m.pose_at(t) - other.pose_at(t)).max() for t in (0.0, 4.44, 9.9)) > 0.01


def test_pose_shape_and_loop_closes(default_scene) -> None:
    m = default_scene.humans[0].motion
    p = m.pose_at(0.0)
    assert p.shape == (13, 3) and np.isfinite(p).all()
    # Looping: the pose just before the period is (almost) the pose at 0 — no teleport at the wrap.
    assert np.abs(m.pose_at(m.period - 1e-4) - p).max() < 1e-3
    np.testing.assert_allclose(m.pose_at(m.period + 2.0), m.pose_at(2.0), atol=1e-9)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_joint_speed_never_exceeds_the_cap(name: str) -> None:
    """Finite differences at 2 ms over a whole loop (independent of the governor's own 5 ms cells)."""
    sc = build_scene(name, 1)
    cap = SCENARIOS[name].speed_cap_mps
    for h in sc.humans:
        ts, p = sample(h.motion, 0.002)
        v = np.linalg.norm(np.diff(p, axis=0), axis=2) / np.diff(ts)[:, None]
        assert v.max() <= cap + 1e-6, f"{name}/{h.id}: {v.max():.3f} m/s > cap {cap}"
        assert v.max() > 0.8 * cap, f"{name}/{h.id}: never moves fast ({v.max():.2f} m/s): cap test vacuous"


def test_cap_holds_at_1ms_in_the_reach(default_scene) -> None:
    m = default_scene.humans[0].motion
    ts, p = sample(m, 0.001, t_end=8.0)  # covers approach and reach
    v = np.linalg.norm(np.diff(p, axis=0), axis=2) / 0.001
    assert v.max() <= 2.0 + 1e-6


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_bone_lengths_constant_and_anatomical(name: str) -> None:
    for h in build_scene(name, 1).humans:
        _, p = sample(h.motion, 0.02)
        lengths = np.stack([np.linalg.norm(p[:, a] - p[:, b], axis=1) for a, b in BONE_INDEX], axis=1)
        np.testing.assert_allclose(lengths, lengths[:1].repeat(len(lengths), 0), atol=1e-9)
        thigh = lengths[0, 4]
        assert 0.35 < thigh < 0.5  # m, adult thigh
        assert 1.45 < p[:, J["head"], 2].max() < 1.85  # head height of a standing adult
        assert p[..., 2].min() > 0.0  # nothing below the floor
        assert p[:, [J["l_ankle"], J["r_ankle"]], 2].min(axis=1).max() < 0.12  # a foot stays on the floor


def _pelvis(p: np.ndarray) -> np.ndarray:
    return p[..., [J["l_hip"], J["r_hip"]], :].mean(axis=-2)


def test_approach_reach_script(default_scene) -> None:
    """Starts ~3 m away, walks up, the right wrist enters the workspace, steps back, walks away."""
    ts, p = sample(default_scene.humans[0].motion, 0.02)
    d = np.linalg.norm(_pelvis(p)[:, :2], axis=1)
    assert 2.7 < d[0] < 3.3
    i_near = int(d.argmin())
    assert d[i_near] < 1.05
    wrist_xy = np.linalg.norm(p[:, J["r_wrist"], :2], axis=1)
    assert wrist_xy.min() < 0.65  # into the workspace, well inside the standing distance
    assert np.abs(p[:, J["l_wrist"], :2]).max() > 0  # left arm present
    assert d[i_near:].max() > 2.5  # goes back to the start
    # Walking speed of the pelvis reaches the scripted 1.2 m/s.
    v = np.linalg.norm(np.diff(_pelvis(p)[:, :2], axis=0), axis=1) / 0.02
    assert 1.1 < v.max() < 1.25


@pytest.mark.parametrize("name,speed", [("walk_toward_1p6", 1.6), ("sprint_2p5", 2.5), ("table_walk_1p6", 1.6),
                                        ("table_sprint_2p5", 2.5)])
def test_walk_speeds(name: str, speed: float) -> None:
    _, p = sample(build_scene(name, 0).humans[0].motion, 0.01)
    v = np.linalg.norm(np.diff(_pelvis(p)[:, :2], axis=0), axis=1) / 0.01
    assert abs(v.max() - speed) < 0.05 * speed


def test_reach_speed_reaches_cap() -> None:
    _, p = sample(build_scene("reach_2p0", 0).humans[0].motion, 0.002)
    v = np.linalg.norm(np.diff(p[:, J["r_wrist"]], axis=0), axis=1) / 0.002
    assert 1.9 < v.max() <= 2.0 + 1e-6


@pytest.mark.parametrize("name,closest", [("table_walk_1p6", TABLE_EDGE_M), ("table_reach_2p0", TABLE_STEP_IN_M),
                                          ("table_approach_reach", TABLE_STEP_IN_M), ("table_sprint_2p5", 0.6)])
def test_table_scenarios_dwell_at_the_table_edge(name: str, closest: float) -> None:
    """The shield scenarios: most of the time at the table edge, in only as close as scripted."""
    ts, p = sample(build_scene(name, 0).humans[0].motion, 0.02)
    d = np.linalg.norm(_pelvis(p)[:, :2], axis=1)
    assert abs(d.min() - closest) < 0.03
    at_table = np.abs(d - TABLE_EDGE_M) < 0.03
    assert at_table.mean() > 0.3  # the person works at the table for a good part of the loop


def test_table_reach_enters_the_robot_region() -> None:
    _, p = sample(build_scene("table_reach_2p0", 0).humans[0].motion, 0.002)
    v = np.linalg.norm(np.diff(p[:, J["r_wrist"]], axis=0), axis=1) / 0.002
    assert 1.9 < v.max() <= 2.0 + 1e-6
    assert np.linalg.norm(p[:, J["r_wrist"], :2], axis=1).min() < 0.55  # the Panda reaches 0.855 m


def test_two_person_ids_and_override() -> None:
    sc = build_scene("two_person", 0)
    assert [h.id for h in sc.humans] == ["h0", "h1"]
    poses = sc.poses_at(5.0)
    assert np.linalg.norm(_pelvis(poses["h0"]) - _pelvis(poses["h1"])) > 0.3
    assert [h.id for h in build_scene("two_person", 0, ("alice", "bob")).humans] == ["alice", "bob"]
    with pytest.raises(ValueError, match="human ids"):
        _build("two_person", 0, ["alice"])
    with pytest.raises(ValueError, match="unknown scenario"):
        _build("nope", 0)
