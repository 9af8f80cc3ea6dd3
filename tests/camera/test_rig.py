"""Pinhole rig: projection against a hand-written Brown-Conrady model, look-at geometry, truth in view."""
from __future__ import annotations

import numpy as np
import pytest

from services.camera.rig import LOOK_AT, MILD_DISTORTION, PinholeCamera, calibration, look_at, sim_rig
from services.camera.simulation import build_scene
from services.camera.simulation.truth import sim_truth
from shared.codec import decode, encode
from shared.messages import Calibration, SimTruth


def brown_conrady(cam: PinholeCamera, X: np.ndarray) -> np.ndarray:
    """Independent oracle: OpenCV's documented model (k1, k2, p1, p2, k3), written out by hand."""
    k1, k2, p1, p2, k3 = cam.dist
    xc = X @ cam.R.T + cam.t
    x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([cam.K[0, 0] * xd + cam.K[0, 2], cam.K[1, 1] * yd + cam.K[1, 2]], axis=1)


@pytest.mark.parametrize("distortion", [False, True])
def test_projection_matches_the_camera_model(distortion: bool) -> None:
    rng = np.random.default_rng(0)
    X = LOOK_AT + rng.uniform(-1.5, 1.5, size=(200, 3))
    for cam in sim_rig(["a", "b"], distortion=distortion):
        uv, z, _ = cam.project(X)
        np.testing.assert_allclose(uv, brown_conrady(cam, X), atol=1e-6)
        np.testing.assert_allclose(z, (X @ cam.R.T + cam.t)[:, 2], atol=1e-12)


def test_look_at_geometry() -> None:
    pos, tgt = np.array([1.0, -3.0, 2.5]), np.array([1.3, 0.0, 0.9])
    cam = look_at("c", pos, tgt, 500.0, 640, 480)
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(cam.R) == pytest.approx(1.0)
    np.testing.assert_allclose(cam.position, pos, atol=1e-12)
    uv, z, vis = cam.project(tgt[None])
    np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-9)  # target on the optical axis
    assert vis[0] and z[0] == pytest.approx(np.linalg.norm(tgt - pos))
    # World up appears as image up (y decreasing): the horizon is level.
    uv2, _, _ = cam.project((tgt + [0, 0, 0.5])[None])
    assert uv2[0, 1] < uv[0, 1] and abs(uv2[0, 0] - uv[0, 0]) < 1e-6
    # Behind the camera: not in view.
    _, zb, vb = cam.project((2 * pos - tgt)[None])
    assert zb[0] < 0 and not vb[0]


def test_rig_cameras_are_apart_and_distance() -> None:
    a, b = sim_rig(["cam0", "cam1"])
    da, db = a.R[2], b.R[2]
    angle = np.degrees(np.arccos(np.clip(da @ db, -1, 1)))
    assert 40.0 <= angle <= 90.0
    for c in (a, b):
        assert 3.0 <= np.linalg.norm(c.position - LOOK_AT) <= 4.5


@pytest.mark.parametrize("scenario", ["approach_reach", "two_person"])
def test_truth_in_image_whenever_in_view(scenario: str) -> None:
    cams = sim_rig(["cam0", "cam1"], distortion=True)
    scene = build_scene(scenario, seed=2)
    seen = 0
    for k, t in enumerate(np.arange(0.0, 18.0, 0.25)):
        for hid, joints in scene.poses_at(float(t)).items():
            tr = sim_truth(hid, scene.name, joints, cams, k, 1.7e9)
            assert tr.joints2d.shape == (2, 13, 2)
            inside = (tr.joints2d[..., 0] >= 0) & (tr.joints2d[..., 0] <= 639) & \
                     (tr.joints2d[..., 1] >= 0) & (tr.joints2d[..., 1] <= 479)
            assert (inside[tr.in_view]).all()
            assert (tr.depth[tr.in_view] > 0).all()
            seen += int(tr.in_view.all())
            np.testing.assert_allclose(tr.joints2d[1], brown_conrady(cams[1], joints), atol=1e-6)
            back = decode(SimTruth, encode(tr))
            np.testing.assert_array_equal(back.joints2d, tr.joints2d)
    # The rig was placed so that the whole scripted scenario is visible in both views.
    assert seen == len(np.arange(0.0, 18.0, 0.25)) * len(scene.humans)


def test_calibration_message_round_trip() -> None:
    cams = sim_rig(["cam0", "cam1"], distortion=True)
    msg = decode(Calibration, encode(calibration(cams)))
    back = [PinholeCamera.from_model(m) for m in msg.cameras]
    for a, b in zip(cams, back):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.dist, b.dist)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
        np.testing.assert_allclose(b.model().projection(), a.K @ np.hstack([a.R, a.t[:, None]]))
    assert list(MILD_DISTORTION) == list(back[0].dist)
