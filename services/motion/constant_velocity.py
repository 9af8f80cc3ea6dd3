"""Constant-velocity baseline predictor (f_mot of Algorithm 1 before the learned model).

Model: each joint moves on a straight line at constant velocity, fitted by least squares to the last
``window`` poses of H (window 2: velocity = last difference, extrapolated from the last pose). The
prediction at step k (time k dt after the last pose) is a linear combination of the window poses,
p_k = sum_i w_i(k) P_i, with w_i(k) = 1/n + (u_i - u_mean)(k - u_mean) / sum_i (u_i - u_mean)^2 in
frame units u_i = -(n-1)..0. So it is exact on linear motion, and its covariance is the exact
propagation of independent per-frame input covariances, sum_i w_i(k)^2 C_i (for n = 2:
(1 + k)^2 C_last + k^2 C_prev, i.e. C_last + (k dt)^2 C_vel plus the cross terms), plus process noise
for what the model ignores: white acceleration of power spectral density q (m^2/s^3) gives a
position variance q (k dt)^3 / 3 per axis (the standard "constant velocity" motion model of tracking,
Bar-Shalom et al., Estimation with Applications to Tracking, 6.2.2). Inputs with NaN in the window
give an all-NaN prediction, which Algorithm 1 refuses.
"""
from __future__ import annotations

import numpy as np

COV_FLOOR_M2 = 1e-8  # (0.1 mm)^2 on the diagonal: keeps covariances SPD when inputs are exact


class ConstantVelocityPredictor:
    """Predictor protocol: predict(poses [K_I, J, 3], covs [K_I, J, 3, 3] | None) -> (means, covs)."""

    name = "constant_velocity"

    def __init__(self, k_in: int, k_pred: int, dt: float, window: int = 2, accel_psd: float = 0.5) -> None:
        if not 2 <= window <= k_in:
            raise ValueError(f"window={window} must be in [2, k_in={k_in}]")
        if dt <= 0 or k_pred < 1 or accel_psd < 0:
            raise ValueError("need dt > 0, k_pred >= 1, accel_psd >= 0")
        self.k_in, self.k_pred, self.dt = k_in, k_pred, dt
        self.window = window
        self.accel_psd = accel_psd
        u = np.arange(-(window - 1), 1, dtype=float)  # frame index of each window pose, last = 0
        k = np.arange(1, k_pred + 1, dtype=float)
        du = u - u.mean()
        # [K_P, n] least-squares extrapolation weights (rows sum to 1: translation equivariant).
        self.weights = 1.0 / window + np.outer(k - u.mean(), du) / (du @ du)
        t = k * dt
        self.process_var = accel_psd * t**3 / 3.0  # [K_P] m^2 per axis

    def predict(self, poses: np.ndarray, covs: np.ndarray | None,
                valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # valid: unused
        p = np.asarray(poses, dtype=np.float64)[-self.window:]
        j = p.shape[1]
        c = (np.zeros((self.window, j, 3, 3)) if covs is None
             else np.asarray(covs, dtype=np.float64)[-self.window:])
        if not (np.isfinite(p).all() and np.isfinite(c).all()):
            return np.full((self.k_pred, j, 3), np.nan), np.full((self.k_pred, j, 3, 3), np.nan)
        w = self.weights
        means = np.einsum("kn,njd->kjd", w, p)
        out = np.einsum("kn,njab->kjab", w * w, c)
        out += (self.process_var + COV_FLOOR_M2)[:, None, None, None] * np.eye(3)
        return means, out
