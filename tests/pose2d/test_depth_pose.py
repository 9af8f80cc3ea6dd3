"""Depth path on synthetic aligned depth frames (no camera, no pyrealsense2).

Scene: a background wall and the person's joints as spheres (radius R) ray-cast into the depth image,
plus D435-like noise c z^2. Oracle: the known 3D joints (Monte Carlo over detector and depth noise)."""
from __future__ import annotations

import time

import numpy as np
import pytest
from scipy import stats

from services.pose2d.depth_pose import DepthModel, DepthPoseEstimator, deproject_with_cov
from services.pose2d.detector import Detection2D
from tests.pose2d.rig import STANDING, camera, project

R_SPHERE = 0.06
WALL_M = 4.5


def _depth_frame(cam, joints, rng, noise_c=0.0042, occluder=None):
    """Per pixel: the nearest sphere surface along the pixel's ray, else the wall (camera z = WALL_M),
    plus noise of std noise_c z^2."""
    h, w = cam.height, cam.width
    v, u = np.mgrid[0:h, 0:w].astype(float)
    rays = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    t_best = np.full((h, w), np.inf)
    Xc = joints @ cam.R.T + cam.t
    spheres = [(c, R_SPHERE) for c in Xc] + ([occluder] if occluder else [])
    for c, r in spheres:  # ray-sphere: t = b - sqrt(b^2 - |c|^2 + r^2), b = d . c
        b = rays @ c
        disc = b**2 - c @ c + r * r
        t = np.where(disc > 0, b - np.sqrt(np.clip(disc, 0, None)), np.inf)
        t_best = np.minimum(t_best, t)
    z = np.where(np.isfinite(t_best), t_best * rays[..., 2], WALL_M)
    # stereo depth noise is spatially correlated (the matcher's window): one draw per 8x8 block, so a
    # small median window does not average it away
    blocks = rng.normal(0, 1, (h // 8 + 1, w // 8 + 1)).repeat(8, axis=0).repeat(8, axis=1)[:h, :w]
    return (z + blocks * noise_c * z**2).astype(np.float32)


def _det(cam, joints, sigma, rng):
    uv = project(cam, joints) + rng.normal(0, sigma, (13, 2))
    return Detection2D(cam=cam.cam, keypoints=uv, cov=np.tile(np.eye(2) * sigma**2, (13, 1, 1)),
                       confidence=np.full(13, 0.9), box=np.array([0, 0, 640, 480.0]), score=0.9, source="test")


@pytest.fixture(scope="module")
def cam():
    return camera("rs", (0.4, -3.5, 1.0), target=(0.0, 0.0, 0.9), f=615.0)


def test_deprojection_jacobian_matches_finite_differences():
    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    uv, z = np.array([[100.0, 400.0]]), np.array([2.5])
    X, _ = deproject_with_cov(uv, np.zeros((1, 2, 2)), z, np.zeros(1), K, 0.0)
    h = 1e-4
    cols = []
    for d in np.eye(3):
        Xp, _ = deproject_with_cov(uv + d[:2] * h, np.zeros((1, 2, 2)), z + d[2] * h, np.zeros(1), K, 0.0)
        Xm, _ = deproject_with_cov(uv - d[:2] * h, np.zeros((1, 2, 2)), z - d[2] * h, np.zeros(1), K, 0.0)
        cols.append((Xp - Xm)[0] / (2 * h))
    J = np.stack(cols, axis=1)
    S = np.diag([4.0, 9.0, 0.01])
    _, C = deproject_with_cov(uv, S[None, :2, :2], z, np.array([0.01]), K, 0.0)
    np.testing.assert_allclose(C[0], J @ S @ J.T, rtol=1e-6)


def test_depth_joints_are_within_their_covariance(cam):
    rng = np.random.default_rng(0)
    est = DepthPoseEstimator(cam, DepthModel(surface_offset_m=R_SPHERE * 0.8, surface_std_m=0.02))
    d2 = []
    for k in range(30):
        J = STANDING + np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 0.0])
        pose = est.estimate(_det(cam, J, 2.0, rng), _depth_frame(cam, J, rng), k, time.time(), "h0", "test")
        assert not pose.ood, pose.ood_reason
        e = pose.joints - J
        d2.append(np.einsum("ji,jik,jk->j", e, np.linalg.inv(pose.covs), e))
        assert np.abs(e).max() < 0.25  # ~5 std of the D435 depth noise at 3.5 m
    cover = float(np.mean(np.concatenate(d2) <= stats.chi2.ppf(0.95, 3)))
    assert 0.9 <= cover <= 1.0, cover


def test_occluder_in_front_of_a_joint_is_ood(cam):
    rng = np.random.default_rng(1)
    est = DepthPoseEstimator(cam)
    J = STANDING.copy()
    wrist_c = (J[6] @ cam.R.T + cam.t)
    occ = (wrist_c * (1.0 - 1.1 / np.linalg.norm(wrist_c)), 0.12)  # a ball 1.1 m in front of the right wrist
    pose = est.estimate(_det(cam, J, 1.0, rng), _depth_frame(cam, J, rng, occluder=occ), 1, time.time(), "h0", "test")
    assert pose.ood and "depth_outlier" in pose.ood_reason
    # a thin occluder closer than 0.8 m to the median depth is not OOD (the rule is the paper's 0.8 m)
    occ_near = (wrist_c * (1.0 - 0.3 / np.linalg.norm(wrist_c)), 0.05)
    pose = est.estimate(_det(cam, J, 1.0, rng), _depth_frame(cam, J, rng, occluder=occ_near), 2, time.time(), "h0", "t")
    assert not pose.ood, pose.ood_reason


def test_depth_holes_and_bad_frames(cam):
    rng = np.random.default_rng(2)
    est = DepthPoseEstimator(cam)
    J = STANDING
    depth = _depth_frame(cam, J, rng)
    u, v = np.rint(project(cam, J)[0]).astype(int)
    depth[v - 4:v + 5, u - 4:u + 5] = 0.0  # no data round the head
    pose = est.estimate(_det(cam, J, 0.5, rng), depth, 1, time.time(), "h0", "test")
    assert pose.ood and "depth_hole" in pose.ood_reason
    empty = np.zeros_like(depth)
    pose = est.estimate(_det(cam, J, 0.5, rng), empty, 2, time.time(), "h0", "test")
    assert pose.ood and pose.joints is None
    with pytest.raises(ValueError, match="align depth to colour"):
        est.estimate(_det(cam, J, 0.5, rng), depth[:100], 3, time.time(), "h0", "test")


def test_realsense_source_says_how_to_install():
    from services.camera.realsense import RealSenseSource, RealSenseUnavailable

    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        with pytest.raises(RealSenseUnavailable, match="pip install pyrealsense2"):
            RealSenseSource()
    else:
        pytest.skip("pyrealsense2 installed: the missing-package message cannot be checked here")
