"""Constant-velocity predictor: exact on lines, covariance = Monte Carlo propagation, NaN refusal."""
from __future__ import annotations

import numpy as np
import pytest

from services.motion.constant_velocity import COV_FLOOR_M2, ConstantVelocityPredictor

DT = 0.04


def linear(k_in: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p0 = rng.normal(size=(13, 3))
    vel = rng.uniform(-2, 2, size=(13, 3))
    t = np.arange(k_in) * DT
    return p0 + vel * t[:, None, None], p0, vel


@pytest.mark.parametrize("window", [2, 3, 7])
def test_exact_on_linear_motion(window):
    rng = np.random.default_rng(window)
    k_in, k_pred = 10, 10
    poses, p0, vel = linear(k_in, rng)
    cv = ConstantVelocityPredictor(k_in, k_pred, DT, window=window, accel_psd=0.3)
    means, covs = cv.predict(poses, None)
    t_future = (k_in - 1 + np.arange(1, k_pred + 1)) * DT
    assert np.allclose(means, p0 + vel * t_future[:, None, None], atol=1e-12)
    assert covs.shape == (k_pred, 13, 3, 3)
    assert (np.linalg.eigvalsh(covs) > 0).all()


def test_covariance_matches_monte_carlo():
    """Oracle: sample the input noise, run the predictor on each sample, compare the empirical
    covariance of the prediction with the analytic one (q = 0 isolates the propagation).
    10,000 samples: relative error of a covariance entry ~ sqrt(2/n) = 1.4 %; we allow 6 %."""
    rng = np.random.default_rng(0)
    k_in, k_pred, window, n = 6, 4, 4, 10_000
    poses, _, _ = linear(k_in, rng)
    a = rng.normal(size=(window, 2, 3, 3)) * 0.02
    covs_in = np.tile(np.eye(3) * 1e-8, (k_in, 2, 1, 1))
    covs_in[-window:] = a @ np.swapaxes(a, -1, -2) + 1e-5 * np.eye(3)
    poses = poses[:, :2]
    cv = ConstantVelocityPredictor(k_in, k_pred, DT, window=window, accel_psd=0.0)
    _, analytic = cv.predict(poses, covs_in)
    chol = np.linalg.cholesky(covs_in)
    noise = np.einsum("tjab,ntjb->ntja", chol, rng.normal(size=(n, k_in, 2, 3)))
    samples = np.stack([cv.predict(poses + e, covs_in)[0] for e in noise])
    dev = samples - samples.mean(0)
    emp = np.einsum("nkja,nkjb->kjab", dev, dev) / (n - 1)
    err = np.linalg.norm(emp - analytic, axis=(-1, -2)) / np.linalg.norm(analytic, axis=(-1, -2))
    assert err.max() < 0.06, err


def test_window_two_closed_form_and_process_noise():
    """Window 2: C_k = (1 + k)^2 C_last + k^2 C_prev + (q (k dt)^3 / 3 + floor) I."""
    rng = np.random.default_rng(3)
    poses, _, _ = linear(5, rng)
    c_prev, c_last = 1e-4 * np.eye(3), 4e-4 * np.eye(3)
    covs = np.tile(np.eye(3) * 1e-3, (5, 13, 1, 1))
    covs[-2], covs[-1] = c_prev, c_last
    q = 0.7
    _, out = ConstantVelocityPredictor(5, 3, DT, window=2, accel_psd=q).predict(poses, covs)
    for k in (1, 2, 3):
        want = (1 + k) ** 2 * c_last + k**2 * c_prev + (q * (k * DT) ** 3 / 3 + COV_FLOOR_M2) * np.eye(3)
        assert np.allclose(out[k - 1], want)


def test_covariance_grows_with_horizon():
    rng = np.random.default_rng(4)
    poses, _, _ = linear(8, rng)
    covs = np.tile(2e-4 * np.eye(3), (8, 13, 1, 1))
    _, out = ConstantVelocityPredictor(8, 10, DT, window=5, accel_psd=0.5).predict(poses, covs)
    assert (np.linalg.eigvalsh(np.diff(out, axis=0)) > 0).all()


def test_nan_in_window_gives_nan_outside_does_not():
    rng = np.random.default_rng(5)
    poses, _, _ = linear(6, rng)
    cv = ConstantVelocityPredictor(6, 3, DT, window=3)
    bad = poses.copy()
    bad[-2, 4, 1] = np.nan
    m, c = cv.predict(bad, None)
    assert np.isnan(m).all() and np.isnan(c).all()
    covs = np.tile(1e-4 * np.eye(3), (6, 13, 1, 1))
    covs[-1, 0, 0, 0] = np.nan
    assert np.isnan(cv.predict(poses, covs)[0]).all()
    old = poses.copy()
    old[0] = np.nan  # outside the window of 3
    assert np.isfinite(cv.predict(old, None)[0]).all()


def test_rejects_bad_parameters():
    with pytest.raises(ValueError):
        ConstantVelocityPredictor(5, 3, DT, window=1)
    with pytest.raises(ValueError):
        ConstantVelocityPredictor(5, 3, DT, window=6)
    with pytest.raises(ValueError):
        ConstantVelocityPredictor(5, 3, -1.0)
