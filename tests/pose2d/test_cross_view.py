"""Cross-view calibration (notes §3.3): recovers known correlation/scale; improves 3D coverage on the simulator."""
from __future__ import annotations

import time

import numpy as np
import pytest
from scipy import stats

from services.pose2d.config import Pose2DSettings
from services.pose2d.cross_view import CrossViewModel, estimate_cross_view
from services.pose2d.detector import StereoInput
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.stereo_pose import StereoPoseEstimator
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, rig, sim_truth


def test_estimator_recovers_scale_and_correlation_despite_outliers():
    rng = np.random.default_rng(0)
    corr = np.array([[1, 0.2, 0.6, 0.1], [0.2, 1, 0.0, 0.7], [0.6, 0.0, 1, 0.1], [0.1, 0.7, 0.1, 1]])
    scale = np.array([1.5, 2.0, 1.2, 0.8])
    z = rng.multivariate_normal(np.zeros(4), corr * np.outer(scale, scale), size=20_000)
    z[rng.random(20_000) < 0.05] += rng.choice([-1, 1], (1, 4)) * 60.0  # 5 % gross errors (OOD rows)
    m = estimate_cross_view(z)
    # the 5-robust-std clip also trims ~0.1 % of the Gaussian tails (-> RMS ~1 % low)
    assert np.allclose(m.scale, scale, rtol=0.03)
    assert np.abs(m.corr - corr).max() < 0.03
    assert np.linalg.eigvalsh(m.corr).min() > 0


def test_fixed_model_and_too_few_rows():
    m = CrossViewModel.fixed(0.4, 0.3)
    assert np.allclose(m.r12, np.diag([0.4, 0.3])) and np.allclose(m.scale, 1)
    with pytest.raises(ValueError):
        estimate_cross_view(np.zeros((5, 4)))


def _coverage(est, det, calib, frames, rng, t0):
    hits = []
    for k in range(frames):
        J = STANDING + np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 1.0), 0.0]) + rng.normal(0, 0.05, (13, 3))
        tr = sim_truth(calib, J, k, stamp=t0 + 0.04 * k)
        tick = StereoInput(tr.stamp, tr.seq, est.cams, truth=tr)
        pose = est.estimate(tick, det.detect(tick), "h0", "simulated")
        if not pose.ood:
            e = pose.joints - J
            hits.append(np.einsum("ji,jik,jk->j", e, np.linalg.inv(pose.covs), e) <= stats.chi2.ppf(0.95, 3))
    return float(np.mean(hits))


def test_calibration_improves_3d_coverage_of_miscalibrated_detector():
    """Notes §3.3 check: sigma reported 0.7x too small plus shared 3D offsets; raw sigma under-covers,
    scaled sigma + cross-view block restores coverage near nominal."""
    calib = rig()
    t0 = time.time() - 100
    s = Pose2DSettings(sigma_miscal=0.7, calibrate_frames=300, seed=3)
    raw = StereoPoseEstimator(calib, s.model_copy(update={"cross_view": "fixed"}), Counters())
    cal = StereoPoseEstimator(calib, s, Counters())
    rng = np.random.default_rng(7)
    # calibration set: the first 300 non-OOD frames of 380, then held-out frames
    _coverage(cal, SimulatedDetector(s, calib), calib, 380, rng, t0)
    assert cal.calibrator.done and cal.model.n_samples > 2000
    assert (cal.model.scale > 1 / 0.7 * 0.95).all()  # at least the miscalibration (offsets add on top)
    held = s.model_copy(update={"seed": 4})
    c_raw = _coverage(raw, SimulatedDetector(held, calib), calib, 400, np.random.default_rng(8), t0 + 20)
    c_cal = _coverage(cal, SimulatedDetector(held, calib), calib, 400, np.random.default_rng(8), t0 + 20)
    assert c_raw < 0.8 and 0.88 < c_cal < 0.99, (c_raw, c_cal)
