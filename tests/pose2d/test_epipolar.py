"""The Sampson epipolar chi-square (services/pose2d/epipolar.py) is chi-square(1) under the covariance it is
given, independent or cross-view correlated; the views-disagree check in the stereo estimator uses it."""
from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.stats import chi2

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from services.pose2d.epipolar import block_diagonal, epipolar_chi2, fundamental_matrix
from services.pose2d.stereo_pose import StereoPoseEstimator
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, project, rig


def _points_and_rig(n: int, seed: int):
    calib = rig(distance=3.0, baseline=1.5)
    rng = np.random.default_rng(seed)
    return calib, rng, rng.uniform([-1.0, -0.5, 0.2], [1.0, 1.0, 1.9], (n, 3))


def _check_chi2_one_dof(q: np.ndarray) -> None:
    assert abs(q.mean() - 1.0) < 0.1
    assert abs((q > chi2.ppf(0.99, 1)).mean() - 0.01) < 0.006


def test_independent_anisotropic_noise():
    calib, rng, X = _points_and_rig(4000, 0)
    c1, c2 = calib.cameras
    A = rng.normal(size=(2, len(X), 2, 2)) * [2.0, 5.0]  # anisotropic, different per point and view
    cov = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(2)
    noise = np.einsum("vnij,vnj->vni", np.linalg.cholesky(cov), rng.normal(size=(2, len(X), 2)))
    F = fundamental_matrix(c1.projection(), c2.projection())
    _check_chi2_one_dof(epipolar_chi2(F, project(c1, X) + noise[0], project(c2, X) + noise[1],
                                      block_diagonal(cov[0], cov[1])))


def test_cross_view_correlated_noise():
    """Correlated pixels (as the calibrated cross-view model has them): the 4x4 covariance's off-diagonal
    block changes var(e); ignoring it would make the statistic wrong."""
    calib, rng, X = _points_and_rig(4000, 1)
    c1, c2 = calib.cameras
    sigma, rho = 3.0, 0.8  # each pixel's error 80 % correlated with the same coordinate in the other view
    sigma_c = np.tile(sigma**2 * np.block([[np.eye(2), rho * np.eye(2)], [rho * np.eye(2), np.eye(2)]]), (len(X), 1, 1))
    noise = rng.normal(size=(len(X), 4)) @ np.linalg.cholesky(sigma_c[0]).T
    F = fundamental_matrix(c1.projection(), c2.projection())
    uv1, uv2 = project(c1, X) + noise[:, :2], project(c2, X) + noise[:, 2:]
    _check_chi2_one_dof(epipolar_chi2(F, uv1, uv2, sigma_c))
    wrong = epipolar_chi2(F, uv1, uv2, block_diagonal(sigma_c[:, :2, :2], sigma_c[:, 2:, 2:]))
    assert wrong.mean() < 0.5  # ignoring the cross block overstates var(e) here (about 1 - rho)


def _dets(calib, shift_px: float, sigma: float = 3.0):
    rng = np.random.default_rng(2)
    out = {}
    for c in calib.cameras:
        uv = project(c, STANDING) + rng.normal(0, sigma, (13, 2))
        if c.cam == "left":
            uv[[3, 5, 7], 1] += shift_px  # three joints mislocated in one view, across the epipolar lines
        out[c.cam] = [Detection2D(cam=c.cam, keypoints=uv, cov=np.tile(np.eye(2) * sigma**2, (13, 1, 1)),
                                  confidence=np.full(13, 0.9), box=np.array([0, 0, 640, 480.0]), score=0.9,
                                  source="test")]
    return out


@pytest.mark.parametrize("shift_px, disagree", [(0.0, False), (6.0, False), (30.0, True), (60.0, True)])
def test_views_that_disagree_beyond_their_sigma_make_the_pose_ood(shift_px, disagree):
    calib = rig(distance=3.0, baseline=1.5)
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    p = est.estimate(StereoInput(stamp=time.time(), seq=1, cams=("left", "right")), _dets(calib, shift_px), "h0", "test")
    assert p.joints is not None
    assert p.ood == disagree and (p.ood_reason == "views_disagree") == disagree


def test_without_the_check_a_disagreeing_pose_is_valid_and_wrong():
    calib = rig(distance=3.0, baseline=1.5)
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed", view_disagreement_chi2=0.0), Counters())
    p = est.estimate(StereoInput(stamp=time.time(), seq=1, cams=("left", "right")), _dets(calib, 60.0), "h0", "test")
    assert not p.ood
    e = p.joints - STANDING
    m2 = np.einsum("ji,jik,jk->j", e, np.linalg.inv(p.covs), e)
    assert m2.max() > 50  # its covariance does not cover the error
