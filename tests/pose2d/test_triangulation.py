"""Triangulation against independent oracles: exact projections, central differences, Monte Carlo."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from services.pose2d.triangulation import (
    cross_correlation_block,
    input_covariance,
    projection_matrix,
    projective_depths,
    triangulate,
    triangulate_points,
    triangulation_jacobian,
    undistort,
    undistort_with_cov,
)
from tests.pose2d.rig import STANDING, project, rig

# A moderate barrel distortion: ~6 px at the image corners of a 640x480, f = 600 camera.
DIST = (-0.08, 0.02, 0.001, -0.0005, 0.0)


def _pmats(calib):
    c1, c2 = calib.cameras
    return projection_matrix(c1.K, c1.R, c1.t), projection_matrix(c2.K, c2.R, c2.t)


def test_exact_on_noise_free_projections():
    calib = rig()
    P1, P2 = _pmats(calib)
    X = triangulate_points(P1, P2, project(calib.cameras[0], STANDING), project(calib.cameras[1], STANDING))
    assert np.abs(X - STANDING).max() < 1e-9
    assert (projective_depths(P1, P2, X) > 2.5).all()


def test_exact_through_undistortion():
    calib = rig(dist=DIST)
    P1, P2 = _pmats(calib)
    uv = [undistort(project(c, STANDING), c.K, c.dist) for c in calib.cameras]
    # cv2.undistortPoints iterated to convergence: sub-micrometre in 3D
    assert np.abs(triangulate_points(P1, P2, *uv) - STANDING).max() < 1e-6


def _numeric_jacobian(P1, P2, c, h=1e-3):
    J = np.zeros((c.shape[0], 3, 4))
    for k in range(4):
        d = np.zeros_like(c)
        d[:, k] = h
        xp = triangulate_points(P1, P2, (c + d)[:, :2], (c + d)[:, 2:])
        xm = triangulate_points(P1, P2, (c - d)[:, :2], (c - d)[:, 2:])
        J[:, :, k] = (xp - xm) / (2 * h)
    return J


def test_jacobian_matches_central_differences_at_noisy_points():
    calib = rig()
    P1, P2 = _pmats(calib)
    rng = np.random.default_rng(3)
    c = np.concatenate([project(cam, STANDING) for cam in calib.cameras], axis=1) + rng.normal(0, 3.0, (13, 4))
    Ja = triangulation_jacobian(P1, P2, c[:, :2], c[:, 2:])
    Jn = _numeric_jacobian(P1, P2, c)
    # central differences on a smooth rational map: truncation O(h^2) ~ 1e-10 relative
    assert np.abs(Ja - Jn).max() / np.abs(Jn).max() < 1e-6


def _mc_setup(dist=(0.0,) * 5):
    """Notes §3.2: cameras 3 m away, baseline 1.5 m, sigma1 = (4, 6), sigma2 = (5, 3) px, rho = 0.4 (u), 0.3 (v)."""
    calib = rig(dist=dist)
    P1, P2 = _pmats(calib)
    X0 = STANDING[7:8]  # left hip, ~1 m high
    uv1, uv2 = project(calib.cameras[0], X0), project(calib.cameras[1], X0)
    cov1 = np.diag([4.0**2, 6.0**2])[None]
    cov2 = np.diag([5.0**2, 3.0**2])[None]
    return calib, P1, P2, X0, uv1, uv2, cov1, cov2, np.array([0.4, 0.3])


def _mc_samples(uv1, uv2, sigma_c, n=20_000, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.multivariate_normal(np.concatenate([uv1[0], uv2[0]]), sigma_c, size=n)
    return c[:, :2], c[:, 2:]


def test_covariance_matches_monte_carlo_with_cross_view_term():
    calib, P1, P2, X0, uv1, uv2, cov1, cov2, rho = _mc_setup()
    X, C = triangulate(P1, P2, uv1, uv2, cov1, cov2, cross=rho, eps=0.0)
    s1, s2 = _mc_samples(uv1, uv2, input_covariance(cov1, cov2, rho)[0])
    Xs = triangulate_points(P1, P2, s1, s2)
    mc_std = Xs.std(axis=0)
    fo_std = np.sqrt(np.diag(C[0]))
    # 20k samples: std estimate ~0.5 % noise; curvature of the map adds < 1 % here
    assert np.allclose(fo_std, mc_std, rtol=0.03), (fo_std, mc_std)
    # the full covariance, not just the diagonal (off-diagonals relative to the largest variance)
    assert np.abs(np.cov(Xs.T) - C[0]).max() < 0.05 * C[0].max()


def test_cross_view_term_matters_for_depth():
    calib, P1, P2, X0, uv1, uv2, cov1, cov2, rho = _mc_setup()
    _, C_with = triangulate(P1, P2, uv1, uv2, cov1, cov2, cross=rho, eps=0.0)
    _, C_without = triangulate(P1, P2, uv1, uv2, cov1, cov2, cross=None, eps=0.0)
    s1, s2 = _mc_samples(uv1, uv2, input_covariance(cov1, cov2, rho)[0], seed=1)
    mc_depth = triangulate_points(P1, P2, s1, s2).std(axis=0)[1]  # world y = depth from the cameras
    assert abs(np.sqrt(C_with[0, 1, 1]) / mc_depth - 1) < 0.03
    assert abs(np.sqrt(C_without[0, 1, 1]) / mc_depth - 1) > 0.10


def test_chi2_coverage_with_isotropic_term():
    calib, P1, P2, X0, uv1, uv2, cov1, cov2, rho = _mc_setup()
    _, C = triangulate(P1, P2, uv1, uv2, cov1, cov2, cross=rho, eps=0.01)
    s1, s2 = _mc_samples(uv1, uv2, input_covariance(cov1, cov2, rho)[0], seed=2)
    e = triangulate_points(P1, P2, s1, s2) - X0
    d2 = np.einsum("ni,ij,nj->n", e, np.linalg.inv(C[0]), e)
    cover = (d2 <= stats.chi2.ppf(0.95, 3)).mean()
    assert 0.95 <= cover < 0.995, cover  # eps adds margin, but must not make the set vacuous


def test_undistortion_covariance_matches_monte_carlo():
    cam = rig(dist=DIST).cameras[0]
    uv = np.array([[40.0, 30.0], [600.0, 450.0], [320.0, 240.0]])  # corners and centre
    cov = np.tile(np.array([[9.0, 2.0], [2.0, 4.0]]), (3, 1, 1))
    uvu, covu = undistort_with_cov(uv, cov, cam.K, cam.dist)
    rng = np.random.default_rng(4)
    for j in range(3):
        s = rng.multivariate_normal(uv[j], cov[j], size=20_000)
        su = undistort(s, cam.K, cam.dist)
        assert np.allclose(np.sqrt(np.diag(covu[j])), su.std(axis=0), rtol=0.03)
    # at the corners undistortion stretches: the covariance must actually change there
    assert np.abs(covu[0] - cov[0]).max() > 0.1


def test_triangulation_with_distortion_end_to_end_monte_carlo():
    """Distorted pixels -> undistort (with covariance) -> triangulate, against Monte Carlo on the raw pixels."""
    calib, P1, P2, X0, _, _, cov1, cov2, rho = _mc_setup(dist=DIST)
    c1, c2 = calib.cameras
    X0 = np.array([[0.9, 0.5, 0.4]])  # off-centre so distortion matters
    d1, d2 = project(c1, X0), project(c2, X0)
    u1, k1 = undistort_with_cov(d1, cov1, c1.K, c1.dist)
    u2, k2 = undistort_with_cov(d2, cov2, c2.K, c2.dist)
    _, C = triangulate(P1, P2, u1, u2, k1, k2, cross=None, eps=0.0)
    rng = np.random.default_rng(5)
    s1 = rng.multivariate_normal(d1[0], cov1[0], 20_000)
    s2 = rng.multivariate_normal(d2[0], cov2[0], 20_000)
    Xs = triangulate_points(P1, P2, undistort(s1, c1.K, c1.dist), undistort(s2, c2.K, c2.dist))
    assert np.allclose(np.sqrt(np.diag(C[0])), Xs.std(axis=0), rtol=0.03)


def test_input_covariance_forms_and_psd_projection():
    cov1 = np.tile(np.diag([4.0, 9.0]), (13, 1, 1))
    cov2 = np.tile(np.diag([1.0, 16.0]), (13, 1, 1))
    sc = input_covariance(cov1, cov2, (0.5, -0.2))
    assert np.allclose(sc[:, 0, 2], 0.5 * 2 * 1) and np.allclose(sc[:, 1, 3], -0.2 * 3 * 4)
    assert np.allclose(sc[:, 0, 3], 0) and np.allclose(sc[:, :2, :2], cov1)
    R4 = np.eye(4)
    R4[0, 2] = R4[2, 0] = 0.5
    R4[1, 3] = R4[3, 1] = -0.2
    assert np.allclose(input_covariance(cov1, cov2, R4), sc)
    assert np.allclose(cross_correlation_block(0.3, 13), 0.3 * np.eye(2))
    # an impossible spec (|R12| entries forcing a negative eigenvalue) is projected to a PSD matrix
    bad = input_covariance(cov1, cov2, np.array([[0.99, 0.99], [0.99, -0.99]]))
    assert np.linalg.eigvalsh(bad).min() > -1e-9
    with pytest.raises(ValueError):
        cross_correlation_block(np.zeros(3), 13)
