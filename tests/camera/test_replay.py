"""Replay of recorded motion: placement in the cell, ping-pong loop without teleports, real H3.6M."""
from __future__ import annotations

import numpy as np
import pytest

from services.camera.config import CameraSettings
from services.camera.simulation import build_scene
from services.camera.simulation.replay import ReplayMotion
from shared.h36m import data_available
from shared.joints import JOINT_INDEX as J


def synthetic(n: int = 50) -> np.ndarray:
    """A rigid 13-point body walking +1 m along x over n frames (25 fps)."""
    rng = np.random.default_rng(0)
    body = rng.uniform(-0.2, 0.2, (13, 3)) + [0, 0, 1.0]
    return body[None] + np.linspace(0, 1, n)[:, None, None] * np.array([1.0, 0.0, 0.0])


def test_placement_interpolation_and_ping_pong() -> None:
    f = synthetic()
    m = ReplayMotion(f, 25.0, place_xy=(2.0, -0.5), yaw=np.pi / 2)
    hips = lambda p: p[..., [J["l_hip"], J["r_hip"]], :2].mean(axis=-2)  # noqa: E731
    path = hips(m.frames)
    np.testing.assert_allclose(0.5 * (path.min(0) + path.max(0)), [2.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(m.frames[-1, 0, :2] - m.frames[0, 0, :2], [0.0, 1.0], atol=1e-12)  # +x -> +y
    np.testing.assert_allclose(m.frames[..., 2], f[..., 2])  # heights untouched
    np.testing.assert_allclose(m.pose_at(0.5 / 25), 0.5 * (m.frames[0] + m.frames[1]))
    assert m.period == pytest.approx(2 * 49 / 25)
    ts = np.arange(0, 2 * m.period, 0.01)
    p = np.stack([m.pose_at(t) for t in ts])
    v = np.linalg.norm(np.diff(p, axis=0), axis=2).max(axis=1) / 0.01
    assert v.max() < 1.05 * 25 / 49  # never faster than the recording: no jump at the loop
    with pytest.raises(ValueError, match="13, 3"):
        ReplayMotion(np.zeros((10, 12, 3)), 25.0)
    with pytest.raises(ValueError, match="NaN"):
        ReplayMotion(np.full((10, 13, 3), np.nan), 25.0)


@pytest.mark.skipif(not data_available(), reason="Human3.6M not available")
def test_real_h36m_replay_in_the_cell() -> None:
    from shared.h36m.dataset import resolve_data_dir

    s = CameraSettings(h36m_dir=str(resolve_data_dir()))
    scene = build_scene(s.scenario, s.seed, h36m_dir=s.h36m_dir, h36m_subject=s.h36m_subject,
                        h36m_action=s.h36m_action, h36m_subaction=s.h36m_subaction)
    assert scene.name == "h36m:S5/walking_1" and [h.id for h in scene.humans] == ["h0"]
    m = scene.humans[0].motion
    p = np.stack([m.pose_at(t) for t in np.arange(0.0, 20.0, 0.04)])
    assert p.shape[1:] == (13, 3) and np.isfinite(p).all()
    assert 1.4 < p[:, J["head"], 2].mean() < 1.9 and p[..., 2].min() > 0.0  # standing, on the floor
    d = np.linalg.norm(p[:, [J["l_hip"], J["r_hip"]], :2].mean(axis=1), axis=1)
    assert d.min() < 1.5 and d.max() > 2.5  # walks through the cell
