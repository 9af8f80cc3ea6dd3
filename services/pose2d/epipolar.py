"""Epipolar geometry of the calibrated pair: the fundamental matrix, the distance of a point to its
epipolar line, and the first-order (Sampson) epipolar chi-square under the pixels' covariances.

For undistorted pixels x1, x2 (homogeneous) of one 3D point, x2^T F x1 = 0 (Hartley & Zisserman 2003,
Sec. 9.2). With noisy pixels the residual e = x2^T F x1 is, to first order, Gaussian with variance
g^T Sigma_c g, g = ((F^T x2)_1, (F^T x2)_2, (F x1)_1, (F x1)_2) its gradient in c = (u1, v1, u2, v2) and
Sigma_c the 4x4 covariance of c (H&Z Sec. 4.2.6, the Sampson error, with anisotropic and cross-view
correlated noise): e^2 / var(e) is chi-square with one degree of freedom for a correct match. It is the
one degree of freedom the two views have beyond the 3D point, so it measures whether they agree.
"""
from __future__ import annotations

import numpy as np


def fundamental_matrix(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """F with x2^T F x1 = 0 for undistorted pixels: F = [e2]_x P2 P1^+, e2 = P2 C1 (H&Z eq. 9.1)."""
    _, _, vt = np.linalg.svd(P1)
    c1 = vt[-1]  # camera-1 centre (homogeneous null vector of P1)
    e2 = P2 @ c1
    ex = np.array([[0.0, -e2[2], e2[1]], [e2[2], 0.0, -e2[0]], [-e2[1], e2[0], 0.0]])
    F = ex @ P2 @ np.linalg.pinv(P1)
    return F / np.linalg.norm(F)


def _homogeneous(uv: np.ndarray) -> np.ndarray:
    return np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)


def epipolar_distances(F: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (px) per joint, [J]: mean of the distance of x2 to
    F x1 in image 2 and of x1 to F^T x2 in image 1."""
    x1, x2 = _homogeneous(uv1), _homogeneous(uv2)
    l2 = x1 @ F.T  # lines in image 2
    l1 = x2 @ F  # lines in image 1
    r = np.abs(np.sum(x2 * l2, axis=1))
    return 0.5 * (r / np.maximum(np.hypot(l2[:, 0], l2[:, 1]), 1e-12) + r / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12))


def block_diagonal(cov1: np.ndarray, cov2: np.ndarray) -> np.ndarray:
    """Sigma_c [J, 4, 4] of two views whose noise is independent, from their [J, 2, 2] covariances."""
    out = np.zeros((cov1.shape[0], 4, 4))
    out[:, :2, :2], out[:, 2:, 2:] = cov1, cov2
    return out


def epipolar_chi2(F: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, sigma_c: np.ndarray) -> np.ndarray:
    """Per-joint Sampson epipolar chi-square [J] (1 dof) of undistorted pixels [J, 2] whose (u1, v1, u2, v2)
    covariance is ``sigma_c`` [J, 4, 4] (module docstring)."""
    x1, x2 = _homogeneous(uv1), _homogeneous(uv2)
    l2 = x1 @ F.T  # F x1: d e / d x2
    l1 = x2 @ F  # F^T x2: d e / d x1
    e = np.sum(x2 * l2, axis=1)
    g = np.concatenate([l1[:, :2], l2[:, :2]], axis=1)
    var = np.einsum("ji,jik,jk->j", g, sigma_c, g)
    return e**2 / np.maximum(var, 1e-300)
