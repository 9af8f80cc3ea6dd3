"""Conformal prediction sets (paper Sec. III-C): scores, calibrators, radii and the calibration artefact.

Score per horizon step k and joint j: A = ||d||_2 / sqrt(lambda_max(C)) with d = truth - mean and C
the predicted covariance. The set B(p_hat, alpha * sqrt(lambda_max(C))) is exactly {A <= alpha}, so
it inherits whatever guarantee alpha was calibrated for:

- ``per_cell`` (the paper): one alpha per (k, j); P(cell covered) >= 1 - eps for every cell.
- ``pooled``: one alpha over all cells; the expected fraction of a window's cells covered >= 1 - eps.
- ``max_score``: one alpha over the per-window maxima of A / w (w fixed per (k, j), fitted on a
  disjoint split or all ones); P(all cells of a window covered) >= 1 - eps. This is what a shield
  checking a whole plan against every joint and step needs (the union bound on per-cell sets is
  vacuous at 130 cells).
- ``*_session``: recordings (sessions), not windows, as the exchangeable unit: each calibration
  recording's own empirical (1 - eps) quantile, then the ceil((R + 1)(1 - delta))-th smallest of the
  R of them. For a new recording exchangeable with the R: P(its own coverage >= 1 - eps) >= 1 - delta.
  Windows of one recording overlap and share person and action, so a pooled quantile over windows
  says nothing per session; a shield runs one session at a time.
- ``per_cell_session_scaled``: the paper's per-(k, j) alpha times one scale c, c calibrated with
  recordings as the unit on what Table II measures, the fraction of a recording's cells covered.
  Leave-one-recording-out: c_r = the smallest scale at which recording r covers >= 1 - eps of its
  cells under the alpha of the other R - 1 recordings; c = the ceil((R + 1)(1 - delta))-th smallest
  c_r. P(a new recording's cell coverage >= 1 - eps) >= 1 - delta nominally, >= 1 - 2 delta in the
  worst case (jackknife+, Barber et al. 2021). Asks one number of the session instead of one per cell,
  so it is far smaller than ``per_cell_session``.
- ``*_binned``: the same with Mondrian bins of the predicted lambda_max (equal-mass edges from the
  calibration data), so the guarantee holds within each bin and survives a test population that is
  more often uncertain than the calibration one. The radius stays a function of C alone.

All quantiles carry the finite-sample correction: the ceil((1 - eps)(n + 1))-th smallest of n
exchangeable scores. Too few scores for the level is an error, never an infinite or silently
clipped radius. Invalid cells (NaN, non-finite or degenerate covariance) are masked, never scored.
"""
from __future__ import annotations

import hashlib
import json
import math
from fractions import Fraction
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared.artefacts import file_sha256  # noqa: F401  (re-exported for callers)
from shared.conformal_quantile import CalibrationError, conformal_quantile, conformal_rank
from shared.joints import JOINT_NAMES

COV_FLOOR_M2 = 1e-6  # (1 mm)^2: lambda_max below this is floored, so A stays finite
SCORE_NAME = "A = ||d||_2 / sqrt(lambda_max(C))"
ARTEFACT_VERSION = 1

CalibratorKind = Literal["per_cell", "pooled", "max_score", "per_cell_binned", "max_score_binned",
                         "per_cell_session", "max_score_session", "per_cell_session_scaled"]
SESSION_DELTA = 0.1  # session-level calibrators: P(a new recording's coverage >= 1 - eps) >= 0.9


# --------------------------------------------------------------------------- scores


def lambda_max(covs: np.ndarray, floor: float = COV_FLOOR_M2) -> np.ndarray:
    """Largest eigenvalue of [..., 3, 3] covariances, floored; NaN where C is non-finite or not PSD."""
    c = np.asarray(covs, dtype=np.float64)
    finite = np.isfinite(c).all(axis=(-1, -2))
    safe = np.where(finite[..., None, None], c, 0.0)
    safe = 0.5 * (safe + np.swapaxes(safe, -1, -2))
    eig = np.linalg.eigvalsh(safe)
    psd = eig[..., 0] >= -1e-9 * np.maximum(np.abs(eig[..., -1]), floor)
    return np.where(finite & psd, np.maximum(eig[..., -1], floor), np.nan)


def scores_from_parts(residual_norm: np.ndarray, lam_max: np.ndarray) -> np.ndarray:
    """A from ||d|| and lambda_max (both [...]); NaN propagates as 'invalid cell'."""
    r = np.asarray(residual_norm, dtype=np.float64)
    lam = np.asarray(lam_max, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = r / np.sqrt(lam)
    return np.where(np.isfinite(a), a, np.nan)


def nonconformity_scores(truth: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Paper eq. (A): truth, means [..., 3], covs [..., 3, 3] -> A [...] (NaN for invalid cells)."""
    d = np.asarray(truth, dtype=np.float64) - np.asarray(means, dtype=np.float64)
    return scores_from_parts(np.linalg.norm(d, axis=-1), lambda_max(covs))


def mahalanobis_scores(truth: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """sqrt(d^T C^-1 d) (ellipsoid ablation); always >= A for the same cell."""
    d = np.asarray(truth, dtype=np.float64) - np.asarray(means, dtype=np.float64)
    sol = np.linalg.solve(np.asarray(covs, dtype=np.float64), d[..., None])[..., 0]
    m2 = (d * sol).sum(-1)
    return np.where(np.isfinite(m2) & (m2 >= 0), np.sqrt(np.maximum(m2, 0.0)), np.nan)


# --------------------------------------------------------------------------- quantiles


def _check_scores(scores: np.ndarray) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 3:
        raise ValueError(f"scores must be [N windows, K steps, J joints], got shape {s.shape}")
    return s


def calibrate_per_cell(scores: np.ndarray, eps: float) -> np.ndarray:
    """The paper's calibrator: alpha[k, j] = conformal quantile of the cell's scores over windows."""
    s = _check_scores(scores)
    out = np.empty(s.shape[1:], dtype=np.float64)
    for k in range(s.shape[1]):
        for j in range(s.shape[2]):
            out[k, j] = conformal_quantile(s[:, k, j], eps)
    return out


def calibrate_pooled(scores: np.ndarray, eps: float) -> np.ndarray:
    """One alpha over all cells (average-over-cells guarantee), broadcast to [K, J].

    Windows, not cells, are exchangeable: the rank is ceil((1 - eps)(n + 1) m) among the n m valid
    scores (m = valid cells per window on average), slightly above the naive cell-level rank."""
    s = _check_scores(scores)
    flat = s[np.isfinite(s)]
    n = int(np.isfinite(s).any(axis=(1, 2)).sum())
    if n == 0:
        raise CalibrationError("no valid calibration cell")
    conformal_rank(n, eps)  # same minimum window count as per cell
    k = min(math.ceil((1 - Fraction(eps)) * (n + 1) * flat.size / n), flat.size)
    alpha = float(np.partition(flat, k - 1)[k - 1])
    return np.full(s.shape[1:], alpha)


def window_max_scores(scores: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Per-window max over valid cells of A / w ([N]); NaN for windows without a valid cell."""
    s = _check_scores(scores)
    w = np.ones(s.shape[1:]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != s.shape[1:] or not (np.isfinite(w).all() and (w > 0).all()):
        raise ValueError(f"weights must be positive and finite with shape {s.shape[1:]}")
    z = s / w
    valid = np.isfinite(z).any(axis=(1, 2))
    out = np.full(s.shape[0], np.nan)
    out[valid] = np.nanmax(z[valid], axis=(1, 2))
    return out


def calibrate_max_score(scores: np.ndarray, eps: float, weights: np.ndarray | None = None) -> np.ndarray:
    """Joint (per-window) calibrator: alpha[k, j] = alpha* w[k, j], alpha* the conformal quantile of
    the per-window maxima of A / w. Valid for any w fixed before seeing these scores."""
    s = _check_scores(scores)
    w = np.ones(s.shape[1:]) if weights is None else np.asarray(weights, dtype=np.float64)
    return conformal_quantile(window_max_scores(s, w), eps) * w


def fit_max_score_weights(scores: np.ndarray, level: float = 0.99) -> np.ndarray:
    """Per-(k, j) normalisers for the max-score calibrator: the empirical ``level`` quantile of each
    cell's scores, scaled to a maximum of 1. Must be fitted on windows disjoint from the ones that
    calibrate alpha*, or the joint guarantee is lost."""
    s = _check_scores(scores)
    q = np.array([[np.nanquantile(s[:, k, j], level) for j in range(s.shape[2])] for k in range(s.shape[1])])
    if not (np.isfinite(q).all() and (q > 0).all()):
        raise CalibrationError("weights need finite positive scores in every cell")
    return q / q.max()


def session_quantile(scores: np.ndarray, group: np.ndarray, eps: float, delta: float = SESSION_DELTA) -> float:
    """ceil((R + 1)(1 - delta))-th smallest of the R per-recording empirical (1 - eps) quantiles.

    Per recording r with n_r valid scores: q_r = the ceil((1 - eps) n_r)-th smallest, so at least a
    fraction 1 - eps of that recording's scores are <= q_r. q of a new exchangeable recording is
    <= the returned value with probability >= 1 - delta (the rank raises CalibrationError if R is
    too small for delta)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    g = np.asarray(group).ravel()
    if g.shape != s.shape:
        raise ValueError(f"group {g.shape} must match scores {s.shape}")
    keep = ~np.isnan(s)
    q = []
    for r in np.unique(g[keep]):
        v = s[keep & (g == r)]
        k = max(math.ceil((1 - Fraction(eps)) * v.size), 1)
        q.append(float(np.partition(v, k - 1)[k - 1]))
    if not q:
        raise CalibrationError("no valid calibration score")
    rank = conformal_rank(len(q), delta)
    return float(np.partition(np.asarray(q), rank - 1)[rank - 1])


def calibrate_per_cell_session(scores: np.ndarray, group: np.ndarray, eps: float,
                               delta: float = SESSION_DELTA) -> np.ndarray:
    """Per-(k, j) session-level alpha: each cell's coverage >= 1 - eps in a new recording w.p. >= 1 - delta."""
    s = _check_scores(scores)
    out = np.empty(s.shape[1:], dtype=np.float64)
    for k in range(s.shape[1]):
        for j in range(s.shape[2]):
            out[k, j] = session_quantile(s[:, k, j], group, eps, delta)
    return out


def session_scale(scores: np.ndarray, group: np.ndarray, eps: float, delta: float = SESSION_DELTA) -> float:
    """Session-level scale c of the paper's per-cell alpha (see ``per_cell_session_scaled`` above).

    Per recording r: ratio = A / alpha_(-r) over its valid cells, alpha_(-r) the per-cell alpha of the
    other recordings; c_r = the ceil((1 - eps) n_r)-th smallest ratio (cells covered at c iff ratio <= c)."""
    s = _check_scores(scores)
    g = np.asarray(group).ravel()
    if g.shape != s.shape[:1]:
        raise ValueError(f"group {g.shape} must have one entry per window ({s.shape[0]})")
    ids = np.unique(g)
    rank = conformal_rank(len(ids), delta)  # fails early if R is too small for delta
    c = []
    for r in ids:
        mine = g == r
        ratio = (s[mine] / calibrate_per_cell(s[~mine], eps)).ravel()
        ratio = ratio[~np.isnan(ratio)]
        if ratio.size == 0:
            continue
        k = max(math.ceil((1 - Fraction(eps)) * ratio.size), 1)
        c.append(float(np.partition(ratio, k - 1)[k - 1]))
    if len(c) < len(ids):
        rank = conformal_rank(len(c), delta)
    return float(np.partition(np.asarray(c), rank - 1)[rank - 1])


def calibrate_per_cell_session_scaled(scores: np.ndarray, group: np.ndarray, eps: float,
                                      delta: float = SESSION_DELTA) -> np.ndarray:
    """alpha[k, j] = c * (paper's per-cell alpha on all recordings), c = ``session_scale``: the
    fraction of a new recording's cells covered is >= 1 - eps w.p. >= 1 - delta (nominal)."""
    return calibrate_per_cell(scores, eps) * session_scale(scores, group, eps, delta)


def calibrate_max_score_session(scores: np.ndarray, group: np.ndarray, eps: float, weights: np.ndarray | None = None,
                                delta: float = SESSION_DELTA) -> np.ndarray:
    """Joint session-level alpha* w: in a new recording, w.p. >= 1 - delta, a fraction >= 1 - eps of its
    windows has every cell covered."""
    s = _check_scores(scores)
    w = np.ones(s.shape[1:]) if weights is None else np.asarray(weights, dtype=np.float64)
    return session_quantile(window_max_scores(s, w), group, eps, delta) * w


def calibrate(scores: np.ndarray, eps: float, kind: CalibratorKind, weights: np.ndarray | None = None) -> np.ndarray:
    """Dispatch on calibrator kind; returns alpha [K, J]."""
    if kind == "per_cell":
        return calibrate_per_cell(scores, eps)
    if kind == "pooled":
        return calibrate_pooled(scores, eps)
    if kind == "max_score":
        return calibrate_max_score(scores, eps, weights)
    raise ValueError(f"unknown calibrator kind {kind!r}")


# --------------------------------------------------------------------------- Mondrian bins of lambda_max


def lambda_bin_edges(lam: np.ndarray, n_bins: int) -> np.ndarray:
    """Equal-mass bin edges of lambda_max per cell: lam [N, K, J] -> edges [K, J, n_bins - 1]."""
    if n_bins < 1:
        raise ValueError("n_bins must be >= 1")
    q = np.arange(1, n_bins) / n_bins
    edges = np.moveaxis(np.nanquantile(np.asarray(lam, dtype=np.float64), q, axis=0), 0, -1)
    if n_bins > 1 and (np.diff(edges, axis=-1) <= 0).any():
        raise CalibrationError("lambda_max does not vary enough for equal-mass bins: use fewer bins")
    return edges


def lambda_bins(lam: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin index of each cell ([..., K, J] -> int [..., K, J]) for edges [K, J, B - 1]."""
    lam = np.asarray(lam, dtype=np.float64)
    e = np.asarray(edges, dtype=np.float64)
    return (lam[..., None] > e).sum(-1)


def _by_bin(scores: np.ndarray, bins: np.ndarray, n_bins: int) -> list[np.ndarray]:
    """Scores [N, K, J] -> per bin b a copy with every cell outside bin b masked (NaN)."""
    return [np.where(bins == b, scores, np.nan) for b in range(n_bins)]


def calibrate_per_cell_binned(scores: np.ndarray, lam: np.ndarray, eps: float, edges: np.ndarray) -> np.ndarray:
    """Mondrian per (k, j, lambda_max bin): alpha [K, J, B]. Coverage >= 1 - eps within every bin, so
    per cell for any mixture of bins (robust to a shift in how often the model is uncertain)."""
    s = _check_scores(scores)
    n_bins = np.asarray(edges).shape[-1] + 1
    parts = _by_bin(s, lambda_bins(lam, edges), n_bins)
    return np.stack([calibrate_per_cell(p, eps) for p in parts], -1)


def fit_max_score_weights_binned(scores: np.ndarray, lam: np.ndarray, edges: np.ndarray, level: float = 0.99) -> np.ndarray:
    """Binned normalisers w [K, J, B] (quantile per cell and bin, max 1); fit on a disjoint split."""
    s = _check_scores(scores)
    n_bins = np.asarray(edges).shape[-1] + 1
    w = np.stack([fit_max_score_weights(p, level) for p in _by_bin(s, lambda_bins(lam, edges), n_bins)], -1)
    return w / w.max()


def select_alpha(alpha: np.ndarray, lam: np.ndarray, edges: np.ndarray | None) -> np.ndarray:
    """alpha [K, J] or [K, J, B] and lambda_max [..., K, J] -> the alpha of each cell [..., K, J]."""
    a = np.asarray(alpha, dtype=np.float64)
    lam = np.asarray(lam, dtype=np.float64)
    if edges is None:
        return np.broadcast_to(a, lam.shape)
    b = np.minimum(lambda_bins(np.where(np.isfinite(lam), lam, 0.0), edges), a.shape[-1] - 1)
    kj = np.indices(a.shape[:2])
    return a[kj[0], kj[1], b]


def calibrate_max_score_binned(
    scores: np.ndarray, lam: np.ndarray, eps: float, weights: np.ndarray, edges: np.ndarray
) -> np.ndarray:
    """Max-score with per-(k, j, bin) weights: alpha [K, J, B] = alpha* w; joint guarantee as before
    (w is a fixed function of the cell and its predicted lambda_max)."""
    s = _check_scores(scores)
    z = s / select_alpha(weights, lam, edges)
    return conformal_quantile(window_max_scores(z), eps) * np.asarray(weights, dtype=np.float64)


# --------------------------------------------------------------------------- sets


def radii_from_alpha(covs: np.ndarray, alpha: np.ndarray, edges: np.ndarray | None = None) -> np.ndarray:
    """r = alpha * sqrt(lambda_max(C)); covs [..., K, J, 3, 3], alpha [K, J] (or [K, J, B] with
    lambda_max bin edges [K, J, B - 1]) -> [..., K, J].

    NaN where C is invalid: the caller must treat that cell as having no set (fallback)."""
    lam = lambda_max(covs)
    return select_alpha(alpha, lam, edges) * np.sqrt(lam)


def covered(truth: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Ball membership ||truth - centre|| <= r ([..., 3], [..., 3], [...] -> bool [...]); NaN -> False."""
    dist = np.linalg.norm(np.asarray(truth, dtype=np.float64) - np.asarray(centers, dtype=np.float64), axis=-1)
    with np.errstate(invalid="ignore"):
        return dist <= np.asarray(radii, dtype=np.float64)


def volume_paper_m3(radii: np.ndarray) -> float:
    """The paper's 'mean set volume': a sphere with the mean radius, 4/3 pi mean(r)^3 (m^3)."""
    r = np.asarray(radii, dtype=np.float64)
    return float(4.0 / 3.0 * math.pi * np.nanmean(r) ** 3)


def volume_mean_m3(radii: np.ndarray) -> float:
    """Mean of per-sphere volumes, mean(4/3 pi r^3) (m^3), the authors' later metric."""
    r = np.asarray(radii, dtype=np.float64)
    return float(np.nanmean(4.0 / 3.0 * math.pi * r**3))


# --------------------------------------------------------------------------- artefact


class CalibrationArtefact(BaseModel):
    """What ships beside the model: enough to reproduce and to refuse a mismatched model.

    ``sha256`` is the hash of the canonical JSON of every other field; ``id`` its first 16 hex
    digits (the calibration id on the occupancy wire)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    version: int = ARTEFACT_VERSION
    epsilon: float = Field(gt=0.0, lt=1.0)
    calibrator: CalibratorKind
    score: str = SCORE_NAME
    alpha: list  # [K, J], or [K, J, B] with lambda_edges
    weights: list | None = None  # max-score normalisers (alpha = alpha* w), same shape as alpha
    lambda_edges: list | None = None  # [K, J, B - 1] lambda_max bin edges (m^2) of Mondrian bins
    n_windows: int = Field(ge=1)
    n_sequences: int = Field(ge=1)
    k_pred: int = Field(ge=1)
    dt_s: float = Field(gt=0.0)
    joint_names: list[str] = Field(default_factory=lambda: list(JOINT_NAMES))
    cov_floor_m2: float = COV_FLOOR_M2
    data: dict[str, str | int | float | list[str]]  # split, subjects, protocol, phases, stride, ...
    protocol: str
    model_id: str
    model_sha256: str
    id: str = ""
    sha256: str = ""

    @field_validator("alpha")
    @classmethod
    def _alpha_ok(cls, v: list) -> list:
        a = np.asarray(v, dtype=np.float64)
        if a.ndim not in (2, 3) or not (np.isfinite(a).all() and (a > 0).all()):
            raise ValueError("alpha must be a finite positive [K, J] or [K, J, B] array")
        return v

    @model_validator(mode="after")
    def _bins_ok(self) -> "CalibrationArtefact":
        a = self.alpha_array()
        if (a.ndim == 3) != (self.lambda_edges is not None):
            raise ValueError("a binned alpha [K, J, B] needs lambda_edges [K, J, B - 1] and vice versa")
        if self.lambda_edges is not None and np.asarray(self.lambda_edges).shape != a.shape[:2] + (a.shape[2] - 1,):
            raise ValueError("lambda_edges must be [K, J, B - 1]")
        return self

    def alpha_array(self) -> np.ndarray:
        """[K, J] or [K, J, B]; axis 0 is the horizon step (K_P = shape[0])."""
        return np.asarray(self.alpha, dtype=np.float64)

    def edges_array(self) -> np.ndarray | None:
        return None if self.lambda_edges is None else np.asarray(self.lambda_edges, dtype=np.float64)

    def content_sha256(self) -> str:
        body = self.model_dump(exclude={"id", "sha256"})
        return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def sealed(self) -> "CalibrationArtefact":
        digest = self.content_sha256()
        return self.model_copy(update={"sha256": digest, "id": f"cal-{digest[:16]}"})


def make_artefact(
    alpha: np.ndarray, *, epsilon: float, calibrator: CalibratorKind, n_windows: int, n_sequences: int,
    dt_s: float, data: dict[str, str | int | float | list[str]], protocol: str, model_id: str,
    model_sha256: str, weights: np.ndarray | None = None, lambda_edges: np.ndarray | None = None,
) -> CalibrationArtefact:
    """Build and seal an artefact (alpha [K, J], or [K, J, B] with lambda_edges [K, J, B - 1])."""
    a = np.asarray(alpha, dtype=np.float64)
    if a.shape[1] != len(JOINT_NAMES):
        raise ValueError(f"alpha must have {len(JOINT_NAMES)} joints, got shape {a.shape}")
    return CalibrationArtefact(
        epsilon=epsilon, calibrator=calibrator, alpha=a.tolist(),
        weights=None if weights is None else np.asarray(weights, dtype=np.float64).tolist(),
        lambda_edges=None if lambda_edges is None else np.asarray(lambda_edges, dtype=np.float64).tolist(),
        n_windows=n_windows, n_sequences=n_sequences, k_pred=a.shape[0], dt_s=dt_s, data=data,
        protocol=protocol, model_id=model_id, model_sha256=model_sha256,
    ).sealed()


def save_calibration(artefact: CalibrationArtefact, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(artefact.sealed().model_dump(), indent=1) + "\n")
    return p


def load_calibration(path: str | Path, model_path: str | Path | None = None) -> CalibrationArtefact:
    """Load and verify an artefact; with ``model_path`` also check it was calibrated for that file.

    Raises CalibrationError on a tampered/corrupt artefact or a model mismatch (the motion service
    must then refuse conformal mode, not publish mis-calibrated sets)."""
    try:
        art = CalibrationArtefact.model_validate_json(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"cannot read calibration artefact {path}: {exc}") from exc
    if art.sha256 != art.content_sha256() or art.id != f"cal-{art.sha256[:16]}":
        raise CalibrationError(f"calibration artefact {path} fails its sha256 check (edited or corrupt)")
    if model_path is not None and file_sha256(model_path) != art.model_sha256:
        raise CalibrationError(
            f"calibration {art.id} was made for model sha256 {art.model_sha256[:12]}..., "
            f"not {model_path}: recalibrate (python -m bench.bench_conformal)"
        )
    return art


def conformal_radii(covs: np.ndarray, artefact: CalibrationArtefact) -> np.ndarray:
    """Motion-service hook: predicted covs [K, J, 3, 3] (or [N, K, J, 3, 3]) -> set radii [K, J] (m).

    NaN marks a cell without a valid covariance: publish it as invalid / fall back to ISO 13855."""
    c = np.asarray(covs, dtype=np.float64)
    alpha = artefact.alpha_array()
    if c.shape[-4:-2] != alpha.shape[:2] or c.shape[-2:] != (3, 3):
        raise ValueError(f"covs shape {c.shape} does not match calibration [K, J] = {alpha.shape[:2]}")
    return radii_from_alpha(c, alpha, artefact.edges_array())
