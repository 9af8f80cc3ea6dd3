"""Uncertainty-aware stereo triangulation (paper Sec. "Human pose"; notes/pose2d_and_stereo.md §3.1-3.2).

Linear least-squares DLT (Hartley & Zisserman 2003, Sec. 12.2, with X_4 = 1) for the mean and its
analytic Jacobian for first-order covariance propagation, so mean and Jacobian come from the same
solver. Everything is vectorised over joints (a per-joint loop would cost ~0.65 ms per person).

For a joint with observation c = (u1, v1, u2, v2) the rows of A (4x4) are
u1 p1^3 - p1^1, v1 p1^3 - p1^2, u2 p2^3 - p2^1, v2 p2^3 - p2^2 (p_i^r = row r of P_i).
With A = [M | b], X minimises ||M X + b||^2. Implicit differentiation of the normal equations
M^T (M X + b) = 0 gives, with rho = A [X; 1], q_k the third row of the camera behind row k and
w_k = q_k . [X; 1] (projective depth):

    dX/dc_k = -(M^T M)^-1 (q_k[:3] rho_k + M_k^T w_k).

The rho term vanishes for noise-free points but is kept: at noisy points it is not zero.
Sigma_X = J Sigma_c J^T + eps^2 I_3, Sigma_c = [[Sigma_1, C12], [C12^T, Sigma_2]] (4x4, px^2).
"""
from __future__ import annotations

import cv2
import numpy as np

# cv2.undistortPoints runs a fixed 5 iterations by default; iterate to convergence instead so the
# central differences below see a smooth map (OpenCV's own doc suggests COUNT + EPS).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
# Step of the central differences of the undistortion map (px). The map is smooth on the scale of
# the image; 0.5 px keeps the O(h^2) error far below the covariance's own accuracy.
UNDISTORT_STEP_PX = 0.5
DEFAULT_EPS_M = 0.01


def projection_matrix(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """P = K [R | t]: world -> undistorted pixels, with x_cam = R x_world + t (OpenCV)."""
    return np.asarray(K, float) @ np.hstack([np.asarray(R, float), np.asarray(t, float).reshape(3, 1)])


def undistort(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Distorted pixels [N, 2] -> undistorted pixels [N, 2] in the same camera matrix (P = K)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    if dist is None or not np.any(dist):
        return uv.reshape(-1, 2).copy()
    out = cv2.undistortPoints(uv, K, np.asarray(dist, np.float64), P=K, criteria=_UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def undistort_with_cov(
    uv: np.ndarray, cov: np.ndarray, K: np.ndarray, dist: np.ndarray, step: float = UNDISTORT_STEP_PX
) -> tuple[np.ndarray, np.ndarray]:
    """Undistort [J, 2] pixels and carry their [J, 2, 2] covariance through the map's Jacobian J_u
    (central differences, one OpenCV call for all 5J points): Sigma' = J_u Sigma J_u^T."""
    uv = np.asarray(uv, np.float64)
    cov = np.asarray(cov, np.float64)
    if dist is None or not np.any(dist):
        return uv.copy(), cov.copy()
    n = uv.shape[0]
    d = np.array([[0.0, 0.0], [step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
    pts = (uv[None, :, :] + d[:, None, :]).reshape(-1, 2)
    und = undistort(pts, K, dist).reshape(5, n, 2)
    ju = np.stack([(und[1] - und[2]) / (2 * step), (und[3] - und[4]) / (2 * step)], axis=-1)  # [J, 2, 2]
    return und[0], ju @ cov @ np.swapaxes(ju, -1, -2)


def dlt_system(P1: np.ndarray, P2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of A [J, 4, 4] and the camera third rows q [4, 4] behind each row (rows 0-1: cam 1)."""
    uv1, uv2 = np.asarray(uv1, np.float64), np.asarray(uv2, np.float64)
    q = np.stack([P1[2], P1[2], P2[2], P2[2]])  # [4, 4]
    base = np.stack([P1[0], P1[1], P2[0], P2[1]])  # [4, 4]
    c = np.concatenate([uv1, uv2], axis=1)  # [J, 4] = (u1, v1, u2, v2)
    A = c[:, :, None] * q[None] - base[None]
    return A, q


def triangulate_points(P1: np.ndarray, P2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """LS-DLT 3D points [J, 3] (world frame when P_i = K_i [R_i | t_i]) from undistorted pixels."""
    A, _ = dlt_system(P1, P2, uv1, uv2)
    M, b = A[..., :3], A[..., 3]
    MtM = np.swapaxes(M, -1, -2) @ M
    return -np.linalg.solve(MtM, (np.swapaxes(M, -1, -2) @ b[..., None]))[..., 0]


def triangulation_jacobian(
    P1: np.ndarray, P2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, X: np.ndarray | None = None
) -> np.ndarray:
    """Analytic dX/dc [J, 3, 4], c = (u1, v1, u2, v2), of :func:`triangulate_points` (residual term kept)."""
    A, q = dlt_system(P1, P2, uv1, uv2)
    M = A[..., :3]
    if X is None:
        X = triangulate_points(P1, P2, uv1, uv2)
    Xh = np.concatenate([X, np.ones((X.shape[0], 1))], axis=1)  # [J, 4]
    rho = np.einsum("jkl,jl->jk", A, Xh)  # [J, 4]
    w = Xh @ q.T  # [J, 4]: w_k = q_k . X~
    # column k: q_k[:3] rho_k + M_k w_k
    rhs = q[None, :, :3] * rho[..., None] + M * w[..., None]  # [J, 4(k), 3]
    MtM = np.swapaxes(M, -1, -2) @ M
    return -np.linalg.solve(MtM, np.swapaxes(rhs, -1, -2))  # [J, 3, 4]


def projective_depths(P1: np.ndarray, P2: np.ndarray, X: np.ndarray) -> np.ndarray:
    """[J, 2] camera depths q . [X; 1] (z_cam for P = K [R | t]); <= 0 means behind that camera."""
    Xh = np.concatenate([X, np.ones((X.shape[0], 1))], axis=1)
    return np.stack([Xh @ P1[2], Xh @ P2[2]], axis=1)


def _sym_sqrt(c: np.ndarray) -> np.ndarray:
    """Symmetric square root of [..., 2, 2] PSD matrices (eigenvalues clipped at 0)."""
    lam, v = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    return (v * np.sqrt(np.clip(lam, 0.0, None))[..., None, :]) @ np.swapaxes(v, -1, -2)


def cross_correlation_block(corr: float | np.ndarray | None, n: int) -> np.ndarray:
    """Normalise a cross-view correlation spec to R12 [J, 2, 2].

    ``corr``: None/0 (independent views); a scalar (same for u and v); (rho_u, rho_v); a 2x2 block
    R12 (row: view-1 channel, column: view-2 channel); a 4x4 correlation matrix of
    (u1, v1, u2, v2) (its off-diagonal block is used); or any of these per joint [J, ...]."""
    if corr is None:
        return np.zeros((n, 2, 2))
    r = np.asarray(corr, np.float64)
    if r.ndim == 0:
        r = r * np.eye(2)
    elif r.shape[-2:] == (4, 4):
        r = r[..., :2, 2:]
    elif r.ndim >= 2 and r.shape[-2:] == (2, 2):
        pass  # already a block (a [2, 2] input is a block, never two per-joint pairs)
    elif r.shape == (2,) or r.shape == (n, 2):
        r = r[..., :, None] * np.eye(2)
    if r.shape[-2:] != (2, 2):
        raise ValueError(f"cross-view correlation of shape {np.shape(corr)} not understood")
    return np.broadcast_to(r, (n, 2, 2)).copy()


def input_covariance(cov1: np.ndarray, cov2: np.ndarray, corr: float | np.ndarray | None = None) -> np.ndarray:
    """Sigma_c [J, 4, 4] from the per-view [J, 2, 2] covariances and a cross-view correlation.

    C12 = S1 R12 S2 with S_i the symmetric square roots of Sigma_i (= D1 R12 D2 for diagonal
    Sigma_i, notes §3.3). The correlation matrix [[I, R12], [R12^T, I]] is projected onto the PSD cone
    first, so Sigma_c is PSD for any input."""
    cov1, cov2 = np.asarray(cov1, np.float64), np.asarray(cov2, np.float64)
    n = cov1.shape[0]
    r12 = cross_correlation_block(corr, n)
    big = np.tile(np.eye(4), (n, 1, 1))
    big[:, :2, 2:] = r12
    big[:, 2:, :2] = np.swapaxes(r12, -1, -2)
    lam, v = np.linalg.eigh(big)
    if (lam < 0).any():
        big = (v * np.clip(lam, 0.0, None)[..., None, :]) @ np.swapaxes(v, -1, -2)
        d = np.sqrt(np.clip(np.diagonal(big, axis1=-2, axis2=-1), 1e-12, None))
        big = big / (d[..., :, None] * d[..., None, :])
    s = np.zeros((n, 4, 4))
    s[:, :2, :2] = _sym_sqrt(cov1)
    s[:, 2:, 2:] = _sym_sqrt(cov2)
    out = s @ big @ s
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def propagate(jac: np.ndarray, sigma_c: np.ndarray, eps: float = DEFAULT_EPS_M) -> np.ndarray:
    """Sigma_X = J Sigma_c J^T + eps^2 I_3, symmetrised: [J, 3, 3] m^2."""
    c = jac @ sigma_c @ np.swapaxes(jac, -1, -2)
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    return c + (eps**2) * np.eye(3)


def triangulate(
    P1: np.ndarray,
    P2: np.ndarray,
    uv1: np.ndarray,
    uv2: np.ndarray,
    cov1: np.ndarray,
    cov2: np.ndarray,
    cross: float | np.ndarray | None = None,
    eps: float = DEFAULT_EPS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """3D joints X [J, 3] and covariances C [J, 3, 3] from undistorted pixels and their covariances.

    ``cross`` is a cross-view correlation spec (:func:`cross_correlation_block`); to pass a full 4x4
    input covariance instead use :func:`triangulate_with_input_cov`. ``eps``: isotropic std (m)."""
    return triangulate_with_input_cov(P1, P2, uv1, uv2, input_covariance(cov1, cov2, cross), eps)


def triangulate_with_input_cov(
    P1: np.ndarray, P2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, sigma_c: np.ndarray, eps: float = DEFAULT_EPS_M
) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`triangulate` with a full 4x4 input covariance Sigma_c ([4, 4] or [J, 4, 4], px^2)."""
    X = triangulate_points(P1, P2, uv1, uv2)
    jac = triangulation_jacobian(P1, P2, uv1, uv2, X)
    sigma_c = np.broadcast_to(np.asarray(sigma_c, np.float64), (X.shape[0], 4, 4))
    return X, propagate(jac, sigma_c, eps)
