"""One pipeline tick: valid poses are consistent with their covariance; every failure becomes OOD without joints."""
from __future__ import annotations

import time

import numpy as np
import pytest

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from services.pose2d.stereo_pose import StereoPoseEstimator
from shared.codec import decode, encode
from shared.messages import Pose3D
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, project, rig


def _det(cam, uv, sigma=3.0, conf=0.9):
    cov = np.tile(np.eye(2) * sigma**2, (13, 1, 1))
    return Detection2D(cam=cam, keypoints=np.asarray(uv, float), cov=cov, confidence=np.full(13, conf),
                       box=np.array([0, 0, 640, 480.0]), score=0.9, source="test")


def _tick(seq=1):
    return StereoInput(stamp=time.time(), seq=seq, cams=("left", "right"))


def _estimate(calib, X, noise=0.0, seed=0, **kw):
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed", **kw), Counters())
    rng = np.random.default_rng(seed)
    dets = {c.cam: [_det(c.cam, project(c, X) + rng.normal(0, noise, (13, 2)), sigma=max(noise, 1e-3))]
            for c in calib.cameras}
    return est.estimate(_tick(), dets, "h0", "test")


def test_valid_pose_errors_are_within_their_covariance():
    calib = rig(dist=(-0.08, 0.02, 0.001, -0.0005, 0.0))
    d2 = []
    for seed in range(40):
        p = _estimate(calib, STANDING, noise=3.0, seed=seed, eps_m=0.0)
        assert not p.ood and p.source == "test"
        e = p.joints - STANDING
        d2.append(np.einsum("ji,jik,jk->j", e, np.linalg.inv(p.covs), e))
    # squared Mahalanobis distances of a correct covariance are chi2(3): mean 3 (520 draws: +-0.2)
    assert 2.5 < np.mean(d2) < 3.5
    roundtrip = decode(Pose3D, encode(p))
    assert np.allclose(roundtrip.joints, p.joints)


@pytest.mark.parametrize("case, reason", [
    ("behind", "triangulation_behind_camera"),
    ("far", "triangulation_out_of_range"),
    ("huge_sigma", "triangulation_huge_covariance"),
    ("nan", "triangulation_nonfinite"),
])
def test_failed_triangulation_is_ood_without_joints(case, reason):
    calib = rig()
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    X = STANDING.copy()
    if case == "behind":
        X = X + np.array([0.0, -6.0, 0.0])  # 3 m behind both cameras: projects, triangulates behind
    if case == "far":
        X = X + np.array([0.0, 12.0, 0.0])
    dets = {c.cam: [_det(c.cam, project(c, X), sigma=400.0 if case == "huge_sigma" else 2.0)] for c in calib.cameras}
    if case == "nan":
        dets["left"][0].keypoints[3] = np.nan
    p = est.estimate(_tick(), dets, "h0", "test")
    assert p.ood and p.joints is None and p.covs is None and p.ood_reason == reason
    assert est.counters.get("ood." + reason) == 1
    decode(Pose3D, encode(p))  # the OOD pose itself is a valid wire message


def test_low_confidence_joint_makes_pose_ood_but_keeps_joints():
    calib = rig()
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    dets = {c.cam: [_det(c.cam, project(c, STANDING))] for c in calib.cameras}
    dets["right"][0].confidence[11] = 0.1
    p = est.estimate(_tick(), dets, "h0", "test")
    assert p.ood and p.ood_reason == "low_confidence" and p.joints is not None


def test_unknown_camera_is_refused_at_start():
    with pytest.raises(ValueError, match="not in the calibration"):
        StereoPoseEstimator(rig(), Pose2DSettings(cams=["left", "top"]), Counters())


def test_output_the_contract_refuses_is_ood_not_raised(monkeypatch):
    """If triangulation ever produced a covariance the contract rejects, the pose is OOD without joints."""
    import services.pose2d.stereo_pose as sp

    calib = rig()
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    X0, C0 = sp.triangulate_with_input_cov(est.P1, est.P2, project(calib.cameras[0], STANDING),
                                           project(calib.cameras[1], STANDING), np.tile(np.eye(4), (13, 1, 1)))
    bad = C0.copy()
    bad[:, 0, 1] += 1e-3  # asymmetric
    monkeypatch.setattr(sp, "triangulate_with_input_cov", lambda *a, **k: (X0, bad))
    dets = {c.cam: [_det(c.cam, project(c, STANDING))] for c in calib.cameras}
    p = est.estimate(_tick(), dets, "h0", "test")
    assert p.ood and p.joints is None and p.ood_reason == "invalid_not_psd"
