"""Conformal sets against independent oracles: rank counting, binomial/Beta coverage bounds on
exchangeable synthetic data, ISO 13855 closed form, brute-force capsule containment."""
from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from services.motion import conformal as cf
from shared import body
from shared.capsules import point_segment_distance
from shared.reachability import iso13855_radii

K, J = 3, 4  # small synthetic windows (the guarantees do not depend on the size)


def _random_spd(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    a = rng.normal(size=shape + (3, 3)) * rng.uniform(0.005, 0.05, size=shape + (1, 1))
    return a @ np.swapaxes(a, -1, -2) + 1e-5 * np.eye(3)


def _gaussian_windows(
    rng: np.random.Generator, n: int, k: int = K, j: int = J, rho: float = 0.0, hetero: bool = True
):
    """Exchangeable windows: per-cell covariance C (random per window), residual ~ N(0, s_kj^2 C)
    with a cell-specific miscalibration s_kj (so per-cell quantiles differ) and optional correlation
    rho between the cells of a window. Returns (scores [n,k,j], covs, residuals)."""
    covs = _random_spd(rng, (n, k, j))
    scale = np.linspace(0.7, 1.6, k * j).reshape(k, j) if hetero else np.ones((k, j))
    z_common = rng.normal(size=(n, 1, 1, 3))
    z = math.sqrt(rho) * z_common + math.sqrt(1 - rho) * rng.normal(size=(n, k, j, 3))
    d = scale[None, :, :, None] * (np.linalg.cholesky(covs) @ z[..., None])[..., 0]
    return cf.scores_from_parts(np.linalg.norm(d, axis=-1), cf.lambda_max(covs)), covs, d


def _coverage_band(n_cal: int, eps: float, n_test: int, tail: float) -> tuple[float, float]:
    """Band for the test coverage of a split-conformal quantile: conditional coverage is
    Beta(k, n + 1 - k) (continuous scores), plus binomial noise of n_test test units."""
    k = cf.conformal_rank(n_cal, eps)
    lo, hi = stats.beta.ppf([tail, 1 - tail], k, n_cal + 1 - k)
    z = stats.norm.ppf(1 - tail)
    return lo - z * math.sqrt(lo * (1 - lo) / n_test) - 1 / n_test, hi + z * math.sqrt(hi * (1 - hi) / n_test) + 1 / n_test


# ----------------------------------------------------------------- order statistic


@given(n=st.integers(1, 5000), eps=st.floats(1e-4, 0.5))
@settings(max_examples=200, deadline=None)
def test_rank_is_smallest_with_enough_mass(n: int, eps: float) -> None:
    """Brute force: the rank is the smallest k with k/(n+1) >= 1 - eps, exactly (or it raises)."""
    ks = [k for k in range(1, n + 1) if Fraction(k, n + 1) >= 1 - Fraction(eps)]
    if not ks:
        with pytest.raises(cf.CalibrationError):
            cf.conformal_rank(n, eps)
    else:
        assert cf.conformal_rank(n, eps) == ks[0]


def test_rank_float_edge_and_too_few() -> None:
    assert cf.conformal_rank(99, 0.01) == 99  # (1-0.01)*100 is 99.00000000000001 in floats
    with pytest.raises(cf.CalibrationError, match="too few"):
        cf.conformal_rank(98, 0.01)
    with pytest.raises(cf.CalibrationError):
        cf.calibrate_per_cell(np.ones((50, K, J)), 0.01)


def test_quantile_counts_ranks() -> None:
    s = np.random.default_rng(0).permutation(np.arange(1.0, 201.0))
    assert cf.conformal_quantile(s, 0.1) == math.ceil(0.9 * 201)  # 181st smallest of 1..200


# ----------------------------------------------------------------- coverage properties


@given(seed=st.integers(0, 2**31 - 1), eps=st.sampled_from([0.05, 0.1, 0.2]), n_cal=st.integers(200, 1500))
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_per_cell_coverage_matches_1_minus_eps(seed: int, eps: float, n_cal: int) -> None:
    rng = np.random.default_rng(seed)
    cal, _, _ = _gaussian_windows(rng, n_cal)
    test, _, _ = _gaussian_windows(rng, 20000)
    alpha = cf.calibrate_per_cell(cal, eps)
    cov = (test <= alpha).mean(axis=0)  # [K, J]
    lo, hi = _coverage_band(n_cal, eps, 20000, tail=1e-5 / (K * J))
    assert (cov >= lo).all() and (cov <= hi).all(), (cov, lo, hi)


@given(seed=st.integers(0, 2**31 - 1), eps=st.sampled_from([0.05, 0.1, 0.2]), n_cal=st.integers(200, 1500),
       rho=st.sampled_from([0.0, 0.5, 0.9]))
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_max_score_joint_coverage_matches_1_minus_eps(seed: int, eps: float, n_cal: int, rho: float) -> None:
    rng = np.random.default_rng(seed)
    cal, _, _ = _gaussian_windows(rng, n_cal, rho=rho)
    test, _, _ = _gaussian_windows(rng, 20000, rho=rho)
    alpha = cf.calibrate_max_score(cal, eps)
    joint = (test <= alpha).all(axis=(1, 2)).mean()
    lo, hi = _coverage_band(n_cal, eps, 20000, tail=1e-5)
    assert lo <= joint <= hi, (joint, lo, hi)


@given(seed=st.integers(0, 2**31 - 1), eps=st.sampled_from([0.05, 0.1]))
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_weighted_max_score_is_valid_and_tighter(seed: int, eps: float) -> None:
    """Weights from a disjoint split keep the joint guarantee and shrink the sets on
    heterogeneous cells (the point of weighting)."""
    rng = np.random.default_rng(seed)
    fit, _, _ = _gaussian_windows(rng, 1000)
    cal, _, _ = _gaussian_windows(rng, 1000)
    test, _, _ = _gaussian_windows(rng, 20000)
    w = cf.fit_max_score_weights(fit, level=1 - eps)
    alpha_w = cf.calibrate_max_score(cal, eps, w)
    alpha_1 = cf.calibrate_max_score(cal, eps)
    lo, hi = _coverage_band(1000, eps, 20000, tail=1e-5)
    assert lo <= (test <= alpha_w).all(axis=(1, 2)).mean() <= hi
    assert alpha_w.mean() < alpha_1.mean()


@given(seed=st.integers(0, 2**31 - 1), eps=st.sampled_from([0.05, 0.1, 0.2]))
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_pooled_average_cell_coverage(seed: int, eps: float) -> None:
    """Pooled alpha: the mean fraction of covered cells per window is >= 1 - eps (in expectation)."""
    rng = np.random.default_rng(seed)
    n_cal = 1000
    cal, _, _ = _gaussian_windows(rng, n_cal)
    test, _, _ = _gaussian_windows(rng, 20000)
    alpha = cf.calibrate_pooled(cal, eps)
    frac = (test <= alpha).mean()
    # Conditional coverage of a pooled quantile concentrates at least as well as a per-window one.
    lo, hi = _coverage_band(n_cal, eps, 20000, tail=1e-5)
    assert lo <= frac <= hi + 1 / n_cal, (frac, lo, hi)


def test_marginal_calibrators_fail_joint_coverage() -> None:
    """The per-window claim needs max-score: per-cell and pooled alpha cover whole windows far
    less often than 1 - eps on independent cells (this test fails if max-score were not needed)."""
    rng = np.random.default_rng(1)
    eps = 0.05
    cal, _, _ = _gaussian_windows(rng, 2000)
    test, _, _ = _gaussian_windows(rng, 20000)
    for alpha in (cf.calibrate_per_cell(cal, eps), cf.calibrate_pooled(cal, eps)):
        assert (test <= alpha).all(axis=(1, 2)).mean() < 1 - 3 * eps
    assert (test <= cf.calibrate_max_score(cal, eps)).all(axis=(1, 2)).mean() > 1 - 1.5 * eps


def test_bonferroni_costs_more_than_max_score() -> None:
    rng = np.random.default_rng(2)
    eps = 0.1
    cal, _, _ = _gaussian_windows(rng, 5000, rho=0.5, hetero=False)
    bonf = cf.calibrate_per_cell(cal, eps / (K * J))
    assert cf.calibrate_max_score(cal, eps).mean() < bonf.mean()


# ----------------------------------------------------------------- scores, sets, invalid cells


def test_score_is_the_ball_membership_and_below_mahalanobis() -> None:
    rng = np.random.default_rng(3)
    covs = _random_spd(rng, (2000,))
    means = rng.normal(size=(2000, 3))
    truth = means + rng.normal(size=(2000, 3)) * 0.05
    a = cf.nonconformity_scores(truth, means, covs)
    lam_brute = np.array([np.linalg.eigvals(c).real.max() for c in covs])
    assert np.allclose(a, np.linalg.norm(truth - means, axis=-1) / np.sqrt(lam_brute))
    assert (a <= cf.mahalanobis_scores(truth, means, covs) + 1e-12).all()
    alpha = np.quantile(a, 0.7)
    r = cf.radii_from_alpha(covs, np.asarray(alpha))
    assert (cf.covered(truth, means, r) == (a <= alpha)).all()


def test_invalid_cells_are_masked_not_scored() -> None:
    rng = np.random.default_rng(4)
    s, covs, d = _gaussian_windows(rng, 300)
    covs[0, 0, 0] = np.nan
    covs[1, 1, 1] = -np.eye(3)  # not PSD
    covs[2, 2, 2] = 0.0  # degenerate: floored to 1 mm^2, finite score
    lam = cf.lambda_max(covs)
    assert np.isnan(lam[0, 0, 0]) and np.isnan(lam[1, 1, 1])
    assert lam[2, 2, 2] == cf.COV_FLOOR_M2
    sc = cf.scores_from_parts(np.linalg.norm(d, axis=-1), lam)
    assert np.isnan(sc[0, 0, 0]) and np.isfinite(sc[2, 2, 2])
    alpha = cf.calibrate_per_cell(sc, 0.1)
    assert np.isfinite(alpha).all()
    assert np.isnan(cf.radii_from_alpha(covs, alpha)[0, 0, 0])
    assert not cf.covered(np.zeros(3), np.zeros(3), np.nan)


def test_volume_metrics() -> None:
    r = np.array([0.1, 0.3])
    assert cf.volume_paper_m3(r) == pytest.approx(4 / 3 * math.pi * 0.2**3)
    assert cf.volume_mean_m3(r) == pytest.approx(4 / 3 * math.pi * (0.1**3 + 0.3**3) / 2)


# ----------------------------------------------------------------- ISO 13855 closed form


def test_iso13855_sets_match_closed_form() -> None:
    """r(t) = 5 mm + v t at t = 40..400 ms: the paper's 0.191 m^3 and the note's other figures."""
    t = 0.04 * np.arange(1, 11)
    r16 = iso13855_radii(t, np.full(13, 0.005), 1.6)
    assert r16.shape == (10, 13)
    assert np.allclose(r16, (0.005 + 1.6 * t)[:, None])
    assert cf.volume_paper_m3(r16) == pytest.approx(4 / 3 * math.pi * 0.357**3, rel=1e-9)
    assert round(cf.volume_paper_m3(r16), 4) == 0.1906
    assert round(cf.volume_paper_m3(iso13855_radii(t, 0.0, 1.6)), 4) == 0.1827
    assert round(cf.volume_mean_m3(r16), 3) == 0.342
    r20 = iso13855_radii(t, 0.005, 2.0)
    assert round(cf.volume_paper_m3(r20), 3) == 0.369
    assert round(cf.volume_mean_m3(r20), 3) == 0.664


# ----------------------------------------------------------------- body-part capsules


def test_capsules_contain_every_point_between_joint_spheres() -> None:
    """Brute force: for random joint spheres, points (1 - l) p_a + l p_b with p_a, p_b anywhere in
    their spheres, plus half the part thickness around them, lie in the part's capsule (distance
    to a densely sampled axis <= capsule radius)."""
    rng = np.random.default_rng(5)
    for _ in range(8):
        centers = rng.normal(size=(13, 3)) * 0.4
        radii = rng.uniform(0.0, 0.3, size=13)
        a, b = body.part_segments(centers)
        pr = body.part_radii(radii)
        ia, ib = body.PART_JOINTS[:, 0], body.PART_JOINTS[:, 1]
        n = 200
        lam = rng.uniform(0, 1, size=(n, 1, 1))
        lam[:2] = np.array([0.0, 1.0])[:, None, None]

        def in_ball(idx: np.ndarray) -> np.ndarray:
            u = rng.normal(size=(n, len(idx), 3))
            u /= np.linalg.norm(u, axis=-1, keepdims=True)
            rad = radii[idx] * rng.uniform(0, 1, size=(n, len(idx))) ** (1 / 3)
            rad[: n // 4] = radii[idx]  # boundary points too
            return centers[idx] + u * rad[..., None]

        pts = (1 - lam) * in_ball(ia) + lam * in_ball(ib)
        v = rng.normal(size=pts.shape)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        pts = pts + v * body.PART_EXTRA[None, :, None]  # the part's surface around that point
        samples = 801
        s = np.linspace(0, 1, samples)[:, None, None]
        axis = (1 - s) * a[None] + s * b[None]  # [S, P, 3]
        dist = np.linalg.norm(pts[:, None] - axis[None], axis=-1).min(axis=1)  # [n, P]
        tol = np.linalg.norm(b - a, axis=-1).max() / (2 * (samples - 1)) + 1e-9  # sampling error
        assert (dist <= pr[None] + tol).all()
        # The closed-form distance agrees with the dense oracle.
        assert np.allclose(point_segment_distance(pts, a[None], b[None]), dist, atol=tol)


# ----------------------------------------------------------------- artefact


def _artefact(alpha: np.ndarray, model_sha: str = "0" * 64) -> cf.CalibrationArtefact:
    return cf.make_artefact(
        alpha, epsilon=0.01, calibrator="max_score", n_windows=1234, n_sequences=56, dt_s=0.04,
        data={"split": "S11", "subjects": ["S11"], "protocol": "deployment"}, protocol="deployment",
        model_id="test", model_sha256=model_sha,
    )


def test_artefact_round_trip_and_tamper(tmp_path) -> None:
    model = tmp_path / "m.pt"
    model.write_bytes(b"weights")
    alpha = np.full((10, 13), 2.5)
    art = _artefact(alpha, cf.file_sha256(model))
    path = cf.save_calibration(art, tmp_path / "cal.json")
    back = cf.load_calibration(path, model_path=model)
    assert back == art and back.id.startswith("cal-") and len(back.sha256) == 64
    covs = np.broadcast_to(np.eye(3) * 0.01, (10, 13, 3, 3))
    assert np.allclose(cf.conformal_radii(covs, back), 0.25)
    with pytest.raises(ValueError, match="does not match"):
        cf.conformal_radii(covs[:5], back)
    doc = json.loads(path.read_text())
    doc["alpha"][0][0] = 1.0
    path.write_text(json.dumps(doc))
    with pytest.raises(cf.CalibrationError, match="sha256"):
        cf.load_calibration(path)
    model.write_bytes(b"other weights")
    cf.save_calibration(art, path)
    with pytest.raises(cf.CalibrationError, match="recalibrate"):
        cf.load_calibration(path, model_path=model)


# ----------------------------------------------------------------- Mondrian bins of lambda_max


def _heteroscedastic(rng: np.random.Generator, n: int, lam_scale: float):
    """Scores whose true spread grows with lambda_max faster than sqrt(lambda_max) (a miscalibrated
    normaliser)."""
    lam = (0.01 * lam_scale * rng.lognormal(0.0, 0.6, size=(n, K, J))) ** 2
    true_sd = np.sqrt(lam) * (lam / 1e-4) ** 0.25
    d = np.linalg.norm(rng.normal(size=(n, K, J, 3)), axis=-1) * true_sd
    return cf.scores_from_parts(d, lam), lam


def test_binned_per_cell_survives_uncertainty_shift_where_plain_fails() -> None:
    """Covariate shift to the uncertain half: test cells whose lambda_max is above the calibration
    median (an edge of the 6 equal-mass bins). Binned sets keep 1 - eps there, plain ones do not."""
    rng = np.random.default_rng(7)
    eps = 0.05
    cal, lam_cal = _heteroscedastic(rng, 8000, 1.0)
    test, lam_test = _heteroscedastic(rng, 20000, 1.0)
    edges = cf.lambda_bin_edges(lam_cal, 6)
    alpha_b = cf.calibrate_per_cell_binned(cal, lam_cal, eps, edges)
    assert alpha_b.shape == (K, J, 6)
    upper = lam_test > edges[..., 2]
    inside_b = test <= cf.select_alpha(alpha_b, lam_test, edges)
    inside_p = test <= cf.calibrate_per_cell(cal, eps)
    cov_b = np.nanmean(np.where(upper, inside_b, np.nan), axis=0)
    cov_p = np.nanmean(np.where(upper, inside_p, np.nan), axis=0)
    assert (cov_b >= 1 - eps - 0.012).all(), cov_b
    assert (cov_p < 1 - eps - 0.015).all(), cov_p  # the plain per-cell alpha under-covers there
    # Same-distribution check: coverage within every (cell, bin) is 1 - eps within binomial bounds.
    test2, lam2 = _heteroscedastic(rng, 30000, 1.0)
    bins = cf.lambda_bins(lam2, edges)
    inside = test2 <= cf.select_alpha(alpha_b, lam2, edges)
    lo, hi = _coverage_band(8000 // 6, eps, 30000 // 6, tail=1e-5 / (K * J * 6))
    for b in range(6):
        cov = np.where(bins == b, inside, np.nan)
        frac = np.nanmean(cov, axis=0)
        assert (frac >= lo - 0.01).all() and (frac <= hi + 0.01).all()


def test_binned_max_score_joint_coverage_and_artefact(tmp_path) -> None:
    rng = np.random.default_rng(8)
    eps = 0.05
    fit, lam_fit = _heteroscedastic(rng, 3000, 1.0)
    cal, lam_cal = _heteroscedastic(rng, 3000, 1.0)
    test, lam_test = _heteroscedastic(rng, 20000, 1.0)
    edges = cf.lambda_bin_edges(lam_fit, 4)
    w = cf.fit_max_score_weights_binned(fit, lam_fit, edges, level=1 - eps)
    alpha = cf.calibrate_max_score_binned(cal, lam_cal, eps, w, edges)
    joint = (test <= cf.select_alpha(alpha, lam_test, edges)).all(axis=(1, 2)).mean()
    lo, hi = _coverage_band(3000, eps, 20000, tail=1e-5)
    assert lo <= joint <= hi, (joint, lo, hi)
    # Artefact with bins: radii through the motion-service hook equal select_alpha * sqrt(lambda).
    alpha13 = np.repeat(alpha[:, :1], 13, axis=1)
    edges13 = np.repeat(edges[:, :1], 13, axis=1)
    art = cf.make_artefact(alpha13, epsilon=eps, calibrator="max_score_binned", n_windows=3000, n_sequences=1,
                           dt_s=0.04, data={"split": "synthetic"}, protocol="synthetic", model_id="t",
                           model_sha256="0" * 64, weights=np.repeat(w[:, :1], 13, axis=1), lambda_edges=edges13)
    back = cf.load_calibration(cf.save_calibration(art, tmp_path / "c.json"))
    covs = _random_spd(rng, (K, 13))
    lam = cf.lambda_max(covs)
    assert np.allclose(cf.conformal_radii(covs, back), cf.select_alpha(alpha13, lam, edges13) * np.sqrt(lam))
    with pytest.raises(ValueError, match="lambda_edges"):
        cf.CalibrationArtefact(**{**art.model_dump(), "lambda_edges": None})


def test_bench_clopper_pearson_matches_exact_binomial_interval() -> None:
    from bench.bench_conformal import clopper_pearson

    for k, n in [(0, 10), (10, 10), (97, 100), (64000, 64673)]:
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        assert clopper_pearson(k, n) == pytest.approx([ci.low, ci.high], abs=1e-9)


def test_bench_recording_bootstrap_ci_resamples_whole_recordings() -> None:
    from bench.bench_conformal import recording_bootstrap_ci

    group = np.repeat(np.arange(20), 50)
    assert recording_bootstrap_ci(np.ones(group.size, bool), group) == [1.0, 1.0]
    # Misses concentrated in 2 of 20 recordings: much wider than the window-level binomial interval.
    hits = ~np.isin(group, [3, 11])
    lo, hi = recording_bootstrap_ci(hits, group)
    assert lo < 0.85 < 0.9 < hi <= 1.0
    window_ci = stats.binomtest(int(hits.sum()), hits.size).proportion_ci(method="exact")
    assert hi - lo > 3 * (window_ci.high - window_ci.low)


# ----------------------------------------------------------------- session-level (recordings exchangeable)


def _sessions(rng: np.random.Generator, n_rec: int, per_rec: int) -> tuple[np.ndarray, np.ndarray]:
    """Hierarchical scores: each recording draws its own difficulty (log-normal scale), its windows
    are exchangeable within it. Returns (scores [n_rec * per_rec, 2, 2], recording id)."""
    scale = np.exp(0.3 * rng.normal(size=(n_rec, 1, 1, 1)))
    s = scale * np.abs(rng.normal(size=(n_rec, per_rec, 2, 2)))
    return s.reshape(-1, 2, 2), np.repeat(np.arange(n_rec), per_rec)


def _new_recording_fraction_floor(n_rec: int, delta: float, n_test: int = 400) -> float:
    """Lower bound on the fraction of n_test new recordings meeting the target: given the calibration
    draw that fraction is Beta(rank, R + 1 - rank) (continuous scores), plus binomial noise."""
    rank = cf.conformal_rank(n_rec, delta)
    return stats.beta.ppf(1e-4, rank, n_rec + 1 - rank) - 4 * math.sqrt(0.25 / n_test)


def _recordings_meeting(test: np.ndarray, group: np.ndarray, alpha: np.ndarray, eps: float) -> np.ndarray:
    """[K, J] fraction of test recordings whose own coverage at alpha is >= 1 - eps."""
    cov = np.stack([(test[group == r] <= alpha).mean(axis=0) for r in np.unique(group)])
    return (cov >= 1 - eps).mean(axis=0)


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_session_calibrator_covers_new_recordings_with_prob_1_minus_delta(seed: int) -> None:
    rng = np.random.default_rng(seed)
    eps, delta, n_rec = 0.05, 0.1, 28
    cal, g_cal = _sessions(rng, n_rec, 300)
    test, g_test = _sessions(rng, 400, 300)
    alpha = cf.calibrate_per_cell_session(cal, g_cal, eps, delta)
    frac = _recordings_meeting(test, g_test, alpha, eps)
    lo = _new_recording_fraction_floor(n_rec, delta)
    assert (frac >= lo).all(), (frac, lo)


def test_pooled_calibrator_promises_nothing_per_recording() -> None:
    """Fixed draw (the pooled fraction varies 0.57-0.84 over calibration draws): the paper's
    pooled-window quantile leaves many new recordings under target, the session one does not."""
    rng = np.random.default_rng(0)
    cal, g_cal = _sessions(rng, 28, 300)
    test, g_test = _sessions(rng, 400, 300)
    frac = _recordings_meeting(test, g_test, cf.calibrate_per_cell_session(cal, g_cal, 0.05, 0.1), 0.05)
    pooled = _recordings_meeting(test, g_test, cf.calibrate_per_cell(cal, 0.05), 0.05)
    assert (pooled < 0.8).all() and (frac > pooled).all(), (pooled, frac)


def test_session_max_score_and_too_few_recordings() -> None:
    rng = np.random.default_rng(3)
    cal, g = _sessions(rng, 28, 300)
    w = np.array([[1.0, 0.5], [0.8, 1.0]])
    alpha = cf.calibrate_max_score_session(cal, g, 0.05, w, delta=0.1)
    per_rec = np.array([cf.window_max_scores(cal[g == r], w) for r in range(28)])
    q = np.sort([np.sort(v)[math.ceil(0.95 * v.size) - 1] for v in per_rec])
    np.testing.assert_allclose(alpha, q[cf.conformal_rank(28, 0.1) - 1] * w)
    with pytest.raises(cf.CalibrationError):
        cf.calibrate_per_cell_session(cal[g < 5], g[g < 5], 0.05, delta=0.1)  # 5 recordings < 9 needed


def _recordings_cell_coverage_meeting(test: np.ndarray, group: np.ndarray, alpha: np.ndarray, eps: float) -> float:
    """Fraction of test recordings whose fraction of covered cells (all windows, steps, joints) >= 1 - eps."""
    cov = np.array([(test[group == r] <= alpha).mean() for r in np.unique(group)])
    return float((cov >= 1 - eps).mean())


@given(seed=st.integers(0, 2**31 - 1))
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_scaled_session_calibrator_covers_new_recordings_cells(seed: int) -> None:
    """Per-cell alpha times the session scale: a new recording's cell coverage >= 1 - eps for a
    fraction of new recordings no lower than the rank statistic allows. 60 calibration recordings make
    the bound tight enough that a median-recording scale (delta = 0.5, about half) fails it; the
    leave-one-out alpha of 59 x 300 windows differs too little here to need jackknife+'s 1 - 2 delta."""
    rng = np.random.default_rng(seed)
    eps, delta, n_rec = 0.05, 0.1, 60
    cal, g_cal = _sessions(rng, n_rec, 300)
    test, g_test = _sessions(rng, 400, 300)
    alpha = cf.calibrate_per_cell_session_scaled(cal, g_cal, eps, delta)
    frac = _recordings_cell_coverage_meeting(test, g_test, alpha, eps)
    lo = _new_recording_fraction_floor(n_rec, delta)
    assert frac >= lo, (frac, lo)
    # The pooled per-cell calibrator, same draw, meets the target in far fewer new recordings.
    assert _recordings_cell_coverage_meeting(test, g_test, cf.calibrate_per_cell(cal, eps), eps) < frac


def test_session_scale_matches_brute_force_oracle() -> None:
    rng = np.random.default_rng(5)
    cal, g = _sessions(rng, 12, 60)
    cal[3, 1, 0] = np.nan  # an invalid cell is skipped, never counted as covered
    eps, delta = 0.1, 0.2
    c_r = []
    for r in range(12):
        alpha = np.array([[np.sort(v[~np.isnan(v)])[math.ceil(0.9 * (np.isfinite(v).sum() + 1)) - 1]
                           for v in cal[g != r][:, k].T] for k in range(2)])
        mine = cal[g == r]
        ok = ~np.isnan(mine)
        # Smallest candidate scale whose covered fraction of the valid cells reaches 1 - eps.
        cands = np.sort((mine / alpha)[ok])
        c_r.append(next(c for c in cands if (mine[ok] <= (c * np.broadcast_to(alpha, mine.shape))[ok]).mean() >= 0.9))
    want = np.sort(c_r)[math.ceil(0.8 * 13) - 1]
    assert cf.session_scale(cal, g, eps, delta) == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(cf.calibrate_per_cell_session_scaled(cal, g, eps, delta),
                               cf.calibrate_per_cell(cal, eps) * want)
    with pytest.raises(cf.CalibrationError):
        cf.session_scale(cal[g < 5], g[g < 5], eps, delta=0.1)  # 5 recordings < 9 needed
