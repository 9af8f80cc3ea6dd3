"""Table II (paper Sec. IV-B): conformal sphere sets vs ISO 13855 on H3.6M, deployment protocol.

Calibrate on S11, test on S5 (split by subject), world coordinates z up, 13 joints, every stride-1
window of both 50 -> 25 fps phases, K_I = 50 observed, K_P = 10 predicted steps (40 ms). Inputs are
ground-truth poses (the model's nominal input covariance), as in the paper's table; ``--inputs
simulated`` uses estimated poses + covariances from the motion model's virtual-stereo simulator
(what the deployed service sees) and writes conformal_estinputs.json / *_estinputs.json artefacts.
Main predictor: models/motion_deployment_j13.pt, else (file missing) the constant-velocity one.

Rows (all through the same sphere-set code path: centre, radius, ball membership):
- ``paper_eps*``: the paper's per-(k, j) calibrator (per-cell guarantee);
- ``scaled_session_eps*``: the same alpha times one scale calibrated with S11's recordings as the
  exchangeable unit (leave one recording out), so that a new recording's fraction of covered cells
  is >= 1 - eps w.p. >= 0.9: the per-cell row that survives the S11 -> S5 shift;
- ``maxscore_eps*``: per-window max-score calibrator with per-(k, j) weights fitted on one half of
  the S11 recordings and alpha* calibrated on the other half (joint guarantee over 13 x 10 cells);
- ``maxscore_unweighted_eps*`` (w = 1, all of S11), ``pooled_eps0.01``, ``ellipsoid_eps0.01``
  (Mahalanobis score), ``*_binned_*`` (Mondrian lambda_max bins; only when C varies) and the
  constant-velocity predictor's rows (``cv_*``) as extras;
- ``iso_1.6`` / ``iso_2.0``: ISO 13855 balls 5 mm + v t around the last observed pose;
- ``iso_capped_maxscore_session_eps0.01``: the deployed row's sets as the motion service publishes
  them with ``iso_cap`` on: services/motion/occupancy_builder.predicted_sets(..., iso_cap=True) per
  test window, i.e. each conformal ball replaced by the ISO 13855 ball (v_max 2.0 m/s, the service
  default, anchored at the window's last input pose, r_meas as the iso rows) where that one is smaller.

Volumes: ``volume_paper_m3`` = 4/3 pi mean(r)^3 (the paper's 0.191 / 0.017), ``volume_mean_m3`` =
mean of per-sphere volumes. Coverage intervals are Clopper-Pearson 95 % over cells / windows; the
windows overlap (stride 1), so the effective sample is closer to the number of recordings.
``time_continuous``: the 50 fps truth 20 ms after each step against the previous step's ball grown
at v (shared.reachability.grow_radius_at). ``aci_monitor`` (maxscore_eps0.01): the online drift
monitor (services/motion/aci.py) replayed over each S5 recording.

Run: ``python -m bench.bench_conformal`` (writes bench/results/conformal.json and the calibration
artefacts models/calibration_*.json; per-cell predictions are cached under runs/conformal_cache/).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import sys
import time
import zlib
from pathlib import Path

import numpy as np
from scipy import stats

from services.motion import conformal as cf
from services.motion.iso13855 import Anchor, Iso13855Sets, measurement_radius
from services.motion.occupancy_builder import ArtefactRadii, predicted_sets
from services.motion.windows import WindowBank, load_sequences
from shared.artefacts import update_manifest
from shared.h36m import resolve_data_dir
from shared.joints import JOINT_NAMES
from shared.reachability import DEPLOYMENT_SPEED, grow_radius_at, iso13855_radii

log = logging.getLogger("bench.conformal")
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "conformal.json"
CACHE_DIR = ROOT / "runs" / "conformal_cache"
MODELS_DIR = ROOT / "models"
K_I, K_P, DT = 50, 10, 0.04
R_MEAS_M = 0.005  # ISO 13855 measurement term of the paper's baseline (floor with estimated inputs)
MEAS_CHI2_LEVEL = 0.99  # estimated inputs: r_meas = sqrt(chi2_3(0.99) lambda_max(C_meas)), as the motion service
CAL_SUBJECT, TEST_SUBJECT = "S11", "S5"
PROTOCOL = "deployment"
N_BINS = 5  # lambda_max bins of the Mondrian rows
INPUTS_DOC = {"gt": "ground-truth poses (model's nominal input covariance)",
              "simulated": "estimated poses: virtual stereo + first-order covariance "
                           "(services/motion/training/estimated_inputs.py), seeded"}
INPUTS_SUFFIX = {"gt": "", "simulated": "_estinputs"}
SIM_RIG_BATCH = 64  # windows sharing one simulated stereo rig
PAPER_ROWS = {"iso_1.6": (97.93, 0.191), "paper_eps0.01": (98.25, 0.017)}
DEPLOYED_ROW = "maxscore_session_eps0.01"  # the motion service's default calibration (services/motion/config.py)
ISO_CAP_V_MAX = DEPLOYMENT_SPEED  # the motion service's default v_max


# --------------------------------------------------------------------------- predictors


class _Model:
    """A batch predictor with an identity: name, model file sha256, batch function."""

    def __init__(self, name: str, sha256: str, path: str, batch, slug: str) -> None:
        self.name, self.sha256, self.path, self.batch, self.slug = name, sha256, path, batch, slug


def _learned(path: str | None) -> _Model:
    from services.motion.learned_predictor import DEFAULT_MODEL_PATH, load_predictor

    chosen = Path(path) if path else DEFAULT_MODEL_PATH
    pred = load_predictor(chosen)
    if (pred.k_in, pred.k_pred, pred.num_joints) != (K_I, K_P, len(JOINT_NAMES)):
        raise SystemExit(f"model {chosen} has k_in/k_pred/J {pred.k_in}/{pred.k_pred}/{pred.num_joints}")
    return _Model(chosen.stem, cf.file_sha256(chosen), str(chosen), pred.predict_batch,
                  chosen.stem)


def _constant_velocity() -> _Model:
    import services.motion.constant_velocity as cvmod

    pred = cvmod.ConstantVelocityPredictor(k_in=K_I, k_pred=K_P, dt=DT)

    def batch(poses: np.ndarray, covs: np.ndarray | None = None, valid: np.ndarray | None = None):
        # The CV predictor is linear per joint: stack windows on the joint axis for one call.
        n, k, j, _ = poses.shape
        c_in = None if covs is None else np.ascontiguousarray(covs.transpose(1, 0, 2, 3, 4)).reshape(k, n * j, 3, 3)
        m, c = pred.predict(np.ascontiguousarray(poses.transpose(1, 0, 2, 3)).reshape(k, n * j, 3), c_in)
        return m.reshape(K_P, n, j, 3).transpose(1, 0, 2, 3), c.reshape(K_P, n, j, 3, 3).transpose(1, 0, 2, 3, 4)

    ident = f"constant_velocity(window={pred.window},accel_psd={pred.accel_psd})"
    return _Model(ident, cf.file_sha256(cvmod.__file__), cvmod.__file__, batch, "constant_velocity")


# --------------------------------------------------------------------------- per-cell quantities


def _windows(subject: str) -> tuple[WindowBank, np.ndarray, np.ndarray]:
    """Stride-1 windows of both phases, their recording id, and the 50 fps mid-step truth source.

    ``mid[m]`` of a phase-p sequence is the 50 fps frame 2m + p + 1, the instant 20 ms after its
    25 fps frame m (taken from the other phase): it checks the sets between discrete steps."""
    seqs = load_sequences([subject], PROTOCOL)
    bank = WindowBank(seqs, K_I + K_P)
    recs = [f"{s.subject}/{s.action}_{s.subaction}" for s in seqs]
    names = sorted(set(recs))
    by_rec = {(r, s.phase): s.positions for r, s in zip(recs, seqs)}
    mids = []
    for r, s in zip(recs, seqs):
        other = by_rec.get((r, 1 - s.phase))
        mid = np.full_like(s.positions, np.nan)
        if other is not None:
            src = other if s.phase == 0 else other[1:]  # 2m+1 -> phase 1 frame m; 2m+2 -> phase 0 frame m+1
            n = min(len(src), len(mid))
            mid[:n] = src[:n]
        mids.append(mid)
    counts = [max(s.positions.shape[0] - (K_I + K_P) + 1, 0) for s in seqs]
    group = np.repeat([names.index(r) for r in recs], counts)
    seq_phase = np.repeat([2 * i + s.phase for i, s in enumerate(seqs)], counts)  # sequence id * 2 + phase
    assert group.shape[0] == len(bank)
    return bank, group, np.concatenate(mids, 0), seq_phase, np.array(names)


def _simulated_inputs(obs: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Estimated-pose inputs (virtual stereo + first-order covariance, the motion model's stage-4
    simulator): noisy poses, covariances [N, K_I, J, 3, 3] and validity [N, K_I]."""
    import torch

    from services.motion.training.estimated_inputs import simulate_estimated_inputs

    gen = torch.Generator().manual_seed(seed)
    parts = [simulate_estimated_inputs(torch.as_tensor(obs[i:i + SIM_RIG_BATCH], dtype=torch.float32), gen)
             for i in range(0, obs.shape[0], SIM_RIG_BATCH)]  # one virtual rig per sub-batch
    return tuple(torch.cat([p[i] for p in parts]).double().numpy() for i in range(3))  # type: ignore[return-value]


def _cells(model: _Model, subject: str, chunk: int, max_windows: int | None, use_cache: bool,
           inputs: str = "gt") -> dict[str, np.ndarray]:
    """Per window, step, joint: ||d||, lambda_max(C), Mahalanobis score, log det C, ISO distance;
    per window and joint the step-0 measurement radius r_meas."""
    data_sha = cf.file_sha256(resolve_data_dir() / f"{subject}.npz")
    key = hashlib.sha256(f"{model.name}|{model.sha256}|{data_sha}|{K_I}|{K_P}|{max_windows}|{inputs}|v6".encode()).hexdigest()[:16]
    cache = CACHE_DIR / f"{subject}_{key}.npz"
    if use_cache and cache.is_file():
        with np.load(cache) as z:
            log.info("%s: cached cells %s", subject, cache.name)
            return {k: z[k] for k in z.files}
    bank, group, mid_src, seq_phase, names = _windows(subject)
    n = len(bank) if max_windows is None else min(len(bank), max_windows)
    idx = np.arange(len(bank)) if n == len(bank) else np.linspace(0, len(bank) - 1, n).astype(np.int64)
    keys = ("dist", "lam", "maha", "logdet", "iso", "mid_dist", "mid_iso")
    out = {k: np.empty((n, K_P, len(JOINT_NAMES)), np.float32) for k in keys}
    out["r_meas"] = np.full((n, len(JOINT_NAMES)), R_MEAS_M)
    mid_offsets = np.arange(K_I - 1, K_I - 1 + K_P)  # truth 20 ms after the last pose and each step 1..K-1
    t0 = time.perf_counter()
    for s in range(0, n, chunk):
        w = bank.gather(idx[s:s + chunk]).astype(np.float64)
        obs, fut = w[:, :K_I], w[:, K_I:]
        if inputs == "simulated":
            # Seeded per chunk position: the same windows get the same noise for every predictor.
            obs, in_covs, valid = _simulated_inputs(obs, seed=zlib.crc32(f"{subject}:{s}".encode()))
            means, covs = model.batch(obs, in_covs, valid)
            out["r_meas"][s:s + chunk] = measurement_radius(in_covs[:, -1], MEAS_CHI2_LEVEL, R_MEAS_M)
        else:
            means, covs = model.batch(obs, None, None)
        out["dist"][s:s + chunk] = np.linalg.norm(fut - means, axis=-1)
        out["lam"][s:s + chunk] = cf.lambda_max(covs)
        out["maha"][s:s + chunk] = cf.mahalanobis_scores(fut, means, covs)
        out["logdet"][s:s + chunk] = np.linalg.slogdet(covs)[1]
        out["iso"][s:s + chunk] = np.linalg.norm(fut - obs[:, -1:], axis=-1)
        mid = mid_src[bank.starts[idx[s:s + chunk]][:, None] + mid_offsets[None]].astype(np.float64)
        # Mid-step k (k = 0..K-1) lies between step k and k+1; step 0 is the last observed pose.
        centres = np.concatenate([obs[:, -1:], means[:, :-1]], axis=1)
        out["mid_dist"][s:s + chunk] = np.linalg.norm(mid - centres, axis=-1)
        out["mid_iso"][s:s + chunk] = np.linalg.norm(mid - obs[:, -1:], axis=-1)
    log.info("%s: %d windows through %s in %.1f s", subject, n, model.name, time.perf_counter() - t0)
    out["group"] = group[idx]
    out["seq_phase"] = seq_phase[idx]
    out["recordings"] = names
    out["n_recordings"] = np.array(len(set(group[idx].tolist())))
    if use_cache:
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        np.savez(cache, **out)
    return out


# --------------------------------------------------------------------------- metrics


def clopper_pearson(k: int, n: int, conf: float = 0.95) -> list[float]:
    a = (1 - conf) / 2
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return [lo, hi]


BOOTSTRAP_DRAWS = 2000


def _per_recording(hits: np.ndarray, group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per recording: sum of the per-window hit fractions and number of windows."""
    ids, inv = np.unique(group, return_inverse=True)
    k = np.bincount(inv, weights=hits.astype(np.float64), minlength=ids.size)
    return k, np.bincount(inv, minlength=ids.size).astype(np.float64)


def recording_bootstrap_ci(hits: np.ndarray, group: np.ndarray, conf: float = 0.95, seed: int = 0) -> list[float]:
    """Percentile CI of a coverage fraction, resampling whole recordings (windows of one recording
    overlap and share the person and action, so they are not independent; recordings are)."""
    k, n = _per_recording(hits, group)
    draw = np.random.default_rng(seed).integers(0, k.size, (BOOTSTRAP_DRAWS, k.size))
    frac = k[draw].sum(1) / n[draw].sum(1)
    a = (1 - conf) / 2
    return np.quantile(frac, [a, 1 - a]).tolist()


def _metrics(inside: np.ndarray, radii: np.ndarray, extra: dict | None = None,
             group: np.ndarray | None = None) -> dict:
    """inside [N, K, J] bool, radii [N, K, J] or broadcastable (m); ``group`` [N] recording ids
    add recording-level bootstrap CIs."""
    r = np.broadcast_to(radii, inside.shape)
    cells, windows = int(inside.size), int(inside.shape[0])
    k_cell, k_win = int(inside.sum()), int(inside.all(axis=(1, 2)).sum())
    vol = 4.0 / 3.0 * math.pi * r.astype(np.float64) ** 3
    miss = 1 - k_win / windows
    m = {
        "per_cell_coverage": k_cell / cells,
        "per_cell_coverage_ci95": clopper_pearson(k_cell, cells),
        "per_window_coverage": k_win / windows,
        "per_window_coverage_ci95": clopper_pearson(k_win, windows),
        "per_window_nines": float(-math.log10(miss)) if miss > 0 else None,
        "volume_paper_m3": cf.volume_paper_m3(r),
        "volume_mean_m3": cf.volume_mean_m3(r),
        "volume_percentiles_m3": dict(zip(("p5", "p50", "p95"), np.percentile(vol, [5, 50, 95]).tolist())),
        "radius_mean_m": float(r.mean()),
        "radius_percentiles_m": dict(zip(("p5", "p50", "p95", "p99"), np.percentile(r, [5, 50, 95, 99]).tolist())),
        "per_step_coverage": inside.mean(axis=(0, 2)).tolist(),
        "per_joint_coverage": dict(zip(JOINT_NAMES, inside.mean(axis=(0, 1)).tolist())),
        "n_cells": cells,
        "n_windows": windows,
    }
    if group is not None:
        cell_hits, win_hits = inside.mean(axis=(1, 2)), inside.all(axis=(1, 2))
        m["per_cell_coverage_ci95_recordings"] = recording_bootstrap_ci(cell_hits, group)
        m["per_window_coverage_ci95_recordings"] = recording_bootstrap_ci(win_hits, group)
        eps = (extra or {}).get("epsilon")
        if eps is not None:  # what the session-level rows promise: each recording's own coverage
            cell = np.divide(*_per_recording(cell_hits, group))
            win = np.divide(*_per_recording(win_hits, group))
            m["recordings_cell_coverage_ge_target"] = float((cell >= 1 - eps).mean())
            m["recordings_window_coverage_ge_target"] = float((win >= 1 - eps).mean())
            m["recording_cell_coverage_min"] = float(cell.min())
            m["recording_window_coverage_min"] = float(win.min())
    if extra:
        m.update(extra)
    return m


def _continuous(test: dict, r: np.ndarray, mid_key: str | np.ndarray) -> dict:
    """Time-continuous extension (paper Sec. III-C, shared.reachability.grow_radius_at): the truth
    20 ms after each step (50 fps frames) against the latest step's ball grown by 20 ms * v.
    Step 0 is the current measurement with radius r_meas. Windows without the 50 fps frame are skipped.
    ``mid_key``: the test key of the mid-step distances to each step's centre, or those distances [N, K, J]."""
    r = np.broadcast_to(r, test["dist"].shape)
    r0 = test["r_meas"].astype(np.float64)[:, None, :]
    r_steps = np.concatenate([r0, r[:, :-1]], axis=1)
    mid = (test[mid_key] if isinstance(mid_key, str) else mid_key).astype(np.float64)
    ok = np.isfinite(mid).all(axis=(1, 2))
    out = {}
    offsets = DT * np.arange(K_P)  # steps 0..K-1; step K's own mid-point is past the horizon
    by_step = np.moveaxis(r_steps[ok], 1, 0)  # [K, N, J]
    for v in (1.6, 2.0):
        grown = np.stack([grow_radius_at(t + DT / 2, offsets, by_step, np.ones(K_P, bool), v) for t in offsets], 1)
        inside_mid = mid[ok] <= grown
        out[f"v{v:.1f}"] = {"mid_step_cell_coverage": float(inside_mid.mean()),
                            "mid_step_window_coverage": float(inside_mid.all(axis=(1, 2)).mean()),
                            "n_windows": int(ok.sum())}
    return out


def _sphere_row(test: dict, alpha: np.ndarray, extra: dict) -> dict:
    """Conformal balls B(mean, alpha sqrt(lambda_max)) on the test windows: inside iff ||d|| <= r."""
    r = alpha * np.sqrt(test["lam"].astype(np.float64))
    m = _metrics(test["dist"] <= r, r, extra, test["group"])
    m["time_continuous"] = _continuous(test, r, "mid_dist")
    return m


def _split_half(group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two disjoint halves of the calibration recordings (alternating by sorted recording id)."""
    ids = np.unique(group)
    first = np.isin(group, ids[0::2])
    return first, ~first


def _binned_rows(rows: dict, prefix: str, tag: str, base: dict, a_cal: np.ndarray, cal: dict, test: dict,
                 eps: float, wfit: np.ndarray, wcal: np.ndarray, data: dict, n_cal: int, n_rec: int) -> list:
    """Mondrian rows on lambda_max bins (equal-mass edges from the calibration split)."""
    lam_cal = cal["lam"].astype(np.float64)
    lam_test = test["lam"].astype(np.float64)
    edges = cf.lambda_bin_edges(lam_cal, N_BINS)
    alpha = cf.calibrate_per_cell_binned(a_cal, lam_cal, eps, edges)
    rows[f"{prefix}paper_binned_{tag}"] = _sphere_row(test, cf.select_alpha(alpha, lam_test, edges), {
        **base, "calibrator": f"per_cell_binned ({N_BINS} equal-mass lambda_max bins per cell)"})
    edges_w = cf.lambda_bin_edges(lam_cal[wfit], N_BINS)
    w = cf.fit_max_score_weights_binned(a_cal[wfit], lam_cal[wfit], edges_w, level=1 - eps)
    alpha_w = cf.calibrate_max_score_binned(a_cal[wcal], lam_cal[wcal], eps, w, edges_w)
    n_half, rec_half = int(wcal.sum()), len(np.unique(cal["group"][wcal]))
    rows[f"{prefix}maxscore_binned_{tag}"] = _sphere_row(test, cf.select_alpha(alpha_w, lam_test, edges_w), {
        **base, "calibrator": f"max_score_binned (weights per cell and {N_BINS} lambda_max bins on half the S11 "
        "recordings, alpha* on the other half)", "n_calibration_windows": n_half, "n_calibration_recordings": rec_half})
    data_w = {**data, "weights_fit": "even-indexed S11 recordings (sorted)", "alpha_star_fit": "odd-indexed S11 recordings"}
    return [("paper_binned", "per_cell_binned", alpha, None, n_cal, n_rec, data, edges),
            ("maxscore_binned", "max_score_binned", alpha_w, w, n_half, rec_half, data_w, edges_w)]


def evaluate(model: _Model, cal: dict, test: dict, eps_list: list[float], prefix: str, artefacts: bool,
             inputs: str = "gt") -> dict:
    """All conformal rows of one predictor (calibrated on ``cal``, measured on ``test``)."""
    a_cal = cf.scores_from_parts(cal["dist"], cal["lam"])
    n_cal, n_rec = int(a_cal.shape[0]), int(cal["n_recordings"])
    data = {"split": f"calibration={CAL_SUBJECT}, test={TEST_SUBJECT} (by subject)", "subjects": [CAL_SUBJECT],
            "protocol": PROTOCOL, "phases": "0,1 (50->25 fps)", "stride": 1, "k_in": K_I,
            "inputs": INPUTS_DOC[inputs]}
    rows: dict[str, dict] = {}
    wfit, wcal = _split_half(cal["group"])
    for eps in eps_list:
        tag = f"eps{eps:g}"
        base = {"epsilon": eps, "n_calibration_windows": n_cal, "n_calibration_recordings": n_rec}
        alpha = cf.calibrate_per_cell(a_cal, eps)
        rows[f"{prefix}paper_{tag}"] = _sphere_row(test, alpha, {**base, "calibrator": "per_cell",
                                                                                 "alpha_mean": float(alpha.mean())})
        arts = [("paper", "per_cell", alpha, None, n_cal, n_rec, data, None)]
        weights = cf.fit_max_score_weights(a_cal[wfit], level=1 - eps)
        alpha_w = cf.calibrate_max_score(a_cal[wcal], eps, weights)
        n_half, rec_half = int(wcal.sum()), len(np.unique(cal["group"][wcal]))
        rows[f"{prefix}maxscore_{tag}"] = _sphere_row(test, alpha_w, {"_alpha": alpha_w.tolist(),
            **base, "calibrator": "max_score (weights on half the S11 recordings, alpha* on the other half)",
            "n_calibration_windows": n_half, "n_calibration_recordings": rec_half,
            "alpha_star": float((alpha_w / weights).mean()), "alpha_mean": float(alpha_w.mean())})
        data_w = {**data, "weights_fit": "even-indexed S11 recordings (sorted)", "alpha_star_fit": "odd-indexed S11 recordings"}
        arts.append(("maxscore", "max_score", alpha_w, weights, n_half, rec_half, data_w, None))
        # Session-level rows: recordings as the exchangeable unit (services/motion/conformal.py).
        sess = {"delta": cf.SESSION_DELTA}
        scale = cf.session_scale(a_cal, cal["group"], eps)
        alpha_c = alpha * scale
        rows[f"{prefix}scaled_session_{tag}"] = _sphere_row(test, alpha_c, {
            **base, **sess, "calibrator": f"per_cell_session_scaled (paper's per-cell alpha x {scale:.4f}: rank "
            f"{cf.conformal_rank(n_rec, cf.SESSION_DELTA)} of the {n_rec} leave-one-recording-out scales)",
            "session_scale": scale, "alpha_mean": float(alpha_c.mean())})
        arts.append(("scaled_session", "per_cell_session_scaled", alpha_c, None, n_cal, n_rec,
                     {**data, "delta": cf.SESSION_DELTA, "session_scale": scale}, None))
        alpha_s = cf.calibrate_per_cell_session(a_cal, cal["group"], eps)
        rows[f"{prefix}session_{tag}"] = _sphere_row(test, alpha_s, {
            **base, **sess, "calibrator": f"per_cell_session (per-recording quantiles, rank "
            f"{cf.conformal_rank(n_rec, cf.SESSION_DELTA)} of {n_rec})", "alpha_mean": float(alpha_s.mean())})
        data_s = {**data, "delta": cf.SESSION_DELTA}
        arts.append(("session", "per_cell_session", alpha_s, None, n_cal, n_rec, data_s, None))
        alpha_sw = cf.calibrate_max_score_session(a_cal[wcal], cal["group"][wcal], eps, weights)
        rows[f"{prefix}maxscore_session_{tag}"] = _sphere_row(test, alpha_sw, {"_alpha": alpha_sw.tolist(),
            **base, **sess, "calibrator": f"max_score_session (weights on half the S11 recordings, alpha* = rank "
            f"{cf.conformal_rank(rec_half, cf.SESSION_DELTA)} of the other {rec_half} recordings' quantiles)",
            "n_calibration_windows": n_half, "n_calibration_recordings": rec_half,
            "alpha_star": float((alpha_sw / weights).mean()), "alpha_mean": float(alpha_sw.mean())})
        arts.append(("maxscore_session", "max_score_session", alpha_sw, weights, n_half, rec_half,
                     {**data_w, "delta": cf.SESSION_DELTA}, None))
        try:
            arts += _binned_rows(rows, prefix, tag, base, a_cal, cal, test, eps, wfit, wcal, data, n_cal, n_rec)
        except cf.CalibrationError as exc:
            log.info("%s: no lambda_max-binned rows (%s)", model.name, exc)
        alpha_1 = cf.calibrate_max_score(a_cal, eps)
        rows[f"{prefix}maxscore_unweighted_{tag}"] = _sphere_row(test, alpha_1, {
            **base, "calibrator": "max_score (w = 1)", "alpha_star": float(alpha_1[0, 0])})
        if eps == eps_list[0]:
            alpha_p = cf.calibrate_pooled(a_cal, eps)
            rows[f"{prefix}pooled_{tag}"] = _sphere_row(test, alpha_p, {
                **base, "calibrator": "pooled", "alpha": float(alpha_p[0, 0])})
            q_m = cf.calibrate_per_cell(cal["maha"].astype(np.float64), eps)
            inside = test["maha"] <= q_m
            # Ellipsoid {d^T C^-1 d <= q^2}: volume 4/3 pi q^3 sqrt(det C); r_eq = its equal-volume radius.
            r_eq = q_m * np.exp(test["logdet"].astype(np.float64) / 6.0)
            rows[f"{prefix}ellipsoid_{tag}"] = _metrics(inside, r_eq, {
                **base, "calibrator": "per_cell (Mahalanobis score)",
                "note": "radius columns are the equal-volume sphere radius of each ellipsoid"}, test["group"])
        if artefacts:
            written = []
            for name, kind, a, w, n, nr, d, e in arts:
                art = cf.make_artefact(a, epsilon=eps, calibrator=kind, n_windows=n, n_sequences=nr, dt_s=DT,
                                       data=d, protocol=PROTOCOL, model_id=model.name, model_sha256=model.sha256,
                                       weights=w, lambda_edges=e)
                path = cf.save_calibration(art, MODELS_DIR / f"calibration_{model.slug}_{name}_{tag}{INPUTS_SUFFIX[inputs]}.json")
                rows[f"{prefix}{name}_{tag}"]["artefact"] = {"path": str(path.relative_to(ROOT)), "id": art.id}
                written.append(path)
            update_manifest(written)
    return rows


def iso_rows(test: dict) -> dict:
    """ISO 13855 balls r_meas + v t around the last observed pose (shared.reachability)."""
    t = DT * np.arange(1, K_P + 1)
    r_meas = test["r_meas"].astype(np.float64)  # [N, J]
    rows = {}
    for v in (1.6, 2.0):
        r = np.moveaxis(iso13855_radii(t, r_meas, v), 0, 1)  # [N, K, J]
        row = _metrics(test["iso"] <= r, r, {"v_max_m_s": v, "r_meas_m": float(r_meas.mean()),
                                             "centre": "last observed pose"}, test["group"])
        # ISO sets are closed-form in t: check the 50 fps mid-step truth against r(t) directly.
        r_mid = np.moveaxis(iso13855_radii(t - DT / 2, r_meas, v), 0, 1)
        mid = test["mid_iso"].astype(np.float64)
        ok = np.isfinite(mid).all(axis=(1, 2))
        inside = mid[ok] <= r_mid[ok]
        row["time_continuous"] = {f"v{v:.1f}": {"mid_step_cell_coverage": float(inside.mean()),
                                                "mid_step_window_coverage": float(inside.all(axis=(1, 2)).mean()),
                                                "n_windows": int(ok.sum())}}
        rows[f"iso_{v:.1f}"] = row
    return rows


class _AlphaRadii:
    """RadiusModel of an in-memory alpha [K, J] (no artefact written: smoke runs, --no-artefacts); the
    same radius formula as ArtefactRadii (services.motion.conformal.radii_from_alpha)."""

    calibration_id = "in-memory alpha (no artefact written)"

    def __init__(self, alpha: np.ndarray, epsilon: float) -> None:
        self.alpha, self.epsilon = np.asarray(alpha, dtype=np.float64), float(epsilon)

    def radii(self, covs: np.ndarray) -> np.ndarray:
        return cf.radii_from_alpha(covs, self.alpha)


def iso_capped_row(test: dict, row: dict, model: _Model, v_max: float = ISO_CAP_V_MAX) -> dict:
    """The conformal row ``row`` as the motion service publishes it with ``iso_cap`` on: per test window,
    services/motion/occupancy_builder.predicted_sets(iso, M, C, radii, iso_cap=True) with the ISO 13855
    sets of services/motion/iso13855.Iso13855Sets (v_max, anchored at the window's last input pose with
    the iso rows' r_meas, age 0) and the row's calibration (its artefact when written, via ArtefactRadii).

    The cells keep distances, not positions, so predicted_sets gets tagged centres (anchor at 0, M at 1)
    and C = lambda_max I (same lambda_max, so the same radii): a cell whose returned centre is the anchor
    is measured with the truth's distance to the last input pose, the others with its distance to M.
    Both iso_cap=False (must reproduce ``row`` exactly) and iso_cap=True go through predicted_sets."""
    lam = test["lam"].astype(np.float64)
    r_meas = test["r_meas"].astype(np.float64)
    n, k, j = lam.shape
    art = row.get("artefact")
    radius_model = (ArtefactRadii(str(ROOT / art["path"]), model.path)
                    if art else _AlphaRadii(np.asarray(row["_alpha"]), row["epsilon"]))
    iso_b = Iso13855Sets(v_max, k, DT, chi2_level=MEAS_CHI2_LEVEL, r_min=R_MEAS_M)
    anchor_pose, means_tag = np.zeros((j, 3)), np.ones((k, j, 3))
    eye = np.eye(3)
    radii = {cap: np.empty((n, k, j)) for cap in (False, True)}
    at_anchor = {cap: np.empty((n, k, j), bool) for cap in (False, True)}
    fallback = np.zeros(n, bool)
    t0 = time.perf_counter()
    for i in range(n):
        iso_sets = iso_b.sets(0.0, Anchor(anchor_pose, r_meas[i], 0.0), j)
        covs = lam[i][..., None, None] * eye
        for cap in (False, True):
            built = predicted_sets(iso_sets, means_tag, covs, radius_model, iso_cap=cap)
            if not built.sets.valid.all():
                raise RuntimeError(f"window {i}: predicted_sets returned invalid steps")
            radii[cap][i] = built.sets.radii[1:]
            at_anchor[cap][i] = (built.sets.centers[1:] == 0.0).all(axis=-1)
            fallback[i] |= built.fallback
    log.info("iso-capped %s: %d windows through predicted_sets in %.1f s", DEPLOYED_ROW, n, time.perf_counter() - t0)

    def inside(cap: bool) -> np.ndarray:
        return np.where(at_anchor[cap], test["iso"] <= radii[cap], test["dist"] <= radii[cap])

    uncapped = _metrics(inside(False), radii[False], None, test["group"])
    same = all(uncapped[key] == row[key] for key in ("per_cell_coverage", "per_window_coverage", "volume_mean_m3"))
    if not same:
        raise RuntimeError(f"predicted_sets(iso_cap=False) does not reproduce {DEPLOYED_ROW}: "
                           f"{[(key, uncapped[key], row[key]) for key in ('per_cell_coverage', 'per_window_coverage', 'volume_mean_m3')]}")
    capped = at_anchor[True] & ~at_anchor[False]
    r = radii[True]
    # mid-step k is measured from step k's centre (step 0: the last input pose, for either centre)
    prev_anchor = np.concatenate([np.ones((n, 1, j), bool), at_anchor[True][:, :-1]], axis=1)
    mid = np.where(prev_anchor, test["mid_iso"], test["mid_dist"])
    m = _metrics(inside(True), r, {
        "epsilon": row["epsilon"],
        "set_construction": f"services.motion.occupancy_builder.predicted_sets(..., iso_cap=True): {DEPLOYED_ROW}'s "
                            f"conformal ball, replaced by the ISO 13855 ball (v_max {v_max} m/s, anchored at the "
                            "window's last input pose) where that is smaller",
        "conformal_row": DEPLOYED_ROW,
        "calibration_id": radius_model.calibration_id,
        "calibration_path": art["path"] if art else None,
        "v_max_m_s": v_max,
        "r_meas_m": float(r_meas.mean()),
        "capped_cell_fraction": float(capped.mean()),
        "capped_cell_fraction_per_step": capped.mean(axis=(0, 2)).tolist(),
        "windows_with_a_capped_cell": float(capped.any(axis=(1, 2)).mean()),
        "fallback_windows": int(fallback.sum()),
        "uncapped_reproduces_row": same,
        "note": "guarantee: P(miss) <= eps + P(speed bound violated); the uncapped row holds eps alone",
    }, test["group"])
    m["time_continuous"] = _continuous(test, r, mid)
    return m


def aci_replay(test: dict, alpha: np.ndarray, eps: float, edges: np.ndarray | None = None) -> dict:
    """Replay the adaptive conformal monitor (services/motion/aci.py) over every S5 recording in time
    order (phase 0 windows, 25 Hz) with the given certified sets; the monitor never changes them."""
    from services.motion.aci import ConformalMonitor

    lam = test["lam"].astype(np.float64)
    r = cf.select_alpha(alpha, lam, edges) * np.sqrt(lam)
    step_scores = (test["dist"] / r).max(axis=2)  # [N, K]: worst joint per step
    group, sp = test["group"], test["seq_phase"]
    per_rec, flagged_total, n_total, episodes = {}, 0, 0, 0
    starts = np.r_[0, np.nonzero(np.diff(sp) != 0)[0] + 1, sp.size]
    for a, b in zip(starts[:-1], starts[1:]):
        if sp[a] % 2:  # phase 1: the same motion 20 ms shifted, skipped
            continue
        g = int(group[a])
        mon = ConformalMonitor(eps, K_P, DT, window=1000)
        flags = []
        for i in range(a, b):
            mon.observe_scores((i - a) * DT, step_scores[i])
            flags.append(mon.flag)
        f = np.array(flags)
        st = mon.status()
        per_rec[str(test["recordings"][g])] = {"windows": int(b - a), "certified_miss_rate": float((step_scores[a:b] > 1).any(axis=1).mean()),
                           "flagged_fraction": float(f.mean()), "adaptive_scale_final": max(st.adaptive_scale)}
        flagged_total += int(f.sum())
        n_total += int(b - a)
        episodes += int((np.diff(np.r_[0, f.astype(int)]) == 1).sum())
    return {"epsilon": eps, "window": 1000, "recordings": len(per_rec), "flagged_fraction": flagged_total / max(n_total, 1),
            "flag_episodes": episodes, "per_recording": per_rec,
            "note": "drift alarm only (long-run average guarantee); certified sets unchanged"}


# --------------------------------------------------------------------------- report


def _mid(m: dict) -> str:
    tc = m.get("time_continuous", {}).get("v2.0")
    return f"{100 * tc['mid_step_cell_coverage']:.2f}" if tc else "-"


def _print_table(rows: dict, model_name: str, n_test: int, n_rec: int, inputs: str) -> None:
    out = sys.stdout
    out.write(f"\nTable II - conformal prediction sets on H3.6M {TEST_SUBJECT} (calibrated on {CAL_SUBJECT}); "
              f"model {model_name}; {n_test} windows from {n_rec} recordings; deployment protocol; "
              f"inputs: {INPUTS_DOC[inputs]}\n")
    hdr = (f"{'method':36s} {'cell cov %':>10s} {'95% CI rec.':>15s} {'window cov %':>12s} {'95% CI rec.':>15s} "
           f"{'V paper m3':>10s} {'V mean m3':>10s} {'r p50/p95 m':>12s} {'mid cov % v2':>12s}")
    out.write(hdr + "\n" + "-" * len(hdr) + "\n")
    for name, (cov, vol) in PAPER_ROWS.items():
        label = "ISO 13855:2010 (paper)" if name.startswith("iso") else "conformal sets (paper)"
        out.write(f"{label:36s} {cov:10.2f} {'':>15s} {'':>12s} {'':>15s} {vol:10.3f}\n")

    def ci(m: dict, key: str) -> str:
        lo, hi = m.get(f"{key}_ci95_recordings", m[f"{key}_ci95"])
        return f"[{100 * lo:.2f},{100 * hi:.2f}]"

    def line(name: str, m: dict) -> str:
        rp = m["radius_percentiles_m"]
        return (f"{name:36s} {100 * m['per_cell_coverage']:10.2f} {ci(m, 'per_cell_coverage'):>15s} "
                f"{100 * m['per_window_coverage']:12.2f} {ci(m, 'per_window_coverage'):>15s} "
                f"{m['volume_paper_m3']:10.4f} {m['volume_mean_m3']:10.4f} "
                f"{rp['p50']:5.3f}/{rp['p95']:5.3f} {_mid(m):>12s}\n")

    for name, m in rows.items():
        out.write(line(name, m))
    capped = f"iso_capped_{DEPLOYED_ROW}"
    if capped in rows:
        c = rows[capped]
        out.write(f"\nISO cap (motion iso_cap=True) on the deployed row: {100 * c['capped_cell_fraction']:.2f} % of cells "
                  f"take the ISO ball ({100 * c['windows_with_a_capped_cell']:.2f} % of windows have one)\n")
        for name in (DEPLOYED_ROW, capped, "iso_2.0"):
            if name in rows:
                out.write(line(name, rows[name]))
    out.write("V paper = 4/3 pi mean(r)^3 (the paper's metric); V mean = mean of per-sphere volumes. "
              "CIs: 95 % bootstrap over whole S5 recordings (windows of a recording overlap; the Clopper-Pearson "
              "*_ci95 in the json assume independent cells/windows and are optimistic).\n"
              "mid cov: truth 20 ms after each step (50 fps) inside the previous step's set grown at 2.0 m/s.\n")


def must_show_summary(rows: dict[str, dict]) -> dict:
    """The issue's two coverage figures at eps = 0.01, read off the rows of this run, with the
    calibrator each comes from (the recording-level ones; the split-conformal rows beside them)."""
    def pick(key: str, *fields: str) -> dict | None:
        return None if key not in rows else {"row": key, **{f: rows[key].get(f) for f in fields}}

    return {
        "per_cell": pick("scaled_session_eps0.01", "per_cell_coverage", "per_cell_coverage_ci95_recordings", "volume_paper_m3"),
        "per_window": pick("maxscore_session_eps0.01", "per_window_coverage", "per_window_coverage_ci95_recordings", "volume_paper_m3"),
        "iso_1.6": pick("iso_1.6", "per_cell_coverage", "volume_paper_m3"),
        "split_conformal_rows": {k: pick(k, "per_cell_coverage", "per_window_coverage", "volume_paper_m3")
                                 for k in ("paper_eps0.01", "maxscore_eps0.01")},
        "why": "S5 recordings are not exchangeable with S11 windows (subject shift), so the split-conformal "
               "per-cell (paper_eps0.01) and max-score (maxscore_eps0.01) calibrators under-cover S5; the "
               "per-cell and max-score calibrators that treat S11 recordings as the exchangeable unit "
               "(services/motion/conformal.py: calibrate_per_cell_session_scaled, maxscore session) are "
               "the ones these figures are read from (the motion service ships maxscore_session_eps0.01)",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--predictor", choices=("learned", "cv"), default="learned",
                    help="main predictor; 'learned' falls back to cv if the model file is missing")
    ap.add_argument("--model", default=None, help="learned model path (default models/motion_deployment_j13.pt)")
    ap.add_argument("--no-cv-rows", action="store_true", help="skip the constant-velocity extra rows")
    ap.add_argument("--max-windows", type=int, default=None, help="subsample windows evenly (smoke runs)")
    ap.add_argument("--chunk", type=int, default=2048)
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--no-artefacts", action="store_true", help="do not write models/calibration_*.json")
    ap.add_argument("--inputs", choices=("gt", "simulated"), default="gt",
                    help="gt: the paper's Table II; simulated: estimated poses + covariances as in deployment")
    ap.add_argument("--out", default=None, help="default bench/results/conformal.json (conformal_estinputs.json)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    t0 = time.perf_counter()
    eps_list = [0.01, 0.001]

    models: list[tuple[str, _Model]] = []
    if args.predictor == "learned":
        try:
            models.append(("", _learned(args.model)))
        except FileNotFoundError as exc:
            log.warning("learned model unavailable (%s): main rows use the constant-velocity predictor", exc)
    cv = _constant_velocity()
    if not models:
        models.append(("", cv))
    elif not args.no_cv_rows:
        models.append(("cv_", cv))

    rows: dict[str, dict] = {}
    meta: dict = {}
    for prefix, model in models:
        cal = _cells(model, CAL_SUBJECT, args.chunk, args.max_windows, not args.no_cache, args.inputs)
        test = _cells(model, TEST_SUBJECT, args.chunk, args.max_windows, not args.no_cache, args.inputs)
        if not prefix:
            test_main = test
            rows.update(iso_rows(test))
            meta = {"model": model.name, "model_sha256": model.sha256, "model_path": model.path,
                    "n_test_windows": int(test["dist"].shape[0]), "n_test_recordings": int(test["n_recordings"]),
                    "n_calibration_windows": int(cal["dist"].shape[0]),
                    "n_calibration_recordings": int(cal["n_recordings"])}
        rows.update(evaluate(model, cal, test, eps_list, prefix, artefacts=not args.no_artefacts
                             and args.max_windows is None, inputs=args.inputs))
        if not prefix and DEPLOYED_ROW in rows:
            rows[f"iso_capped_{DEPLOYED_ROW}"] = iso_capped_row(test, rows[DEPLOYED_ROW], model)
    main = next(k for k in ("maxscore_eps0.01",) if k in rows)
    rows[main]["aci_monitor"] = aci_replay(test_main, np.asarray(rows[main]["_alpha"]), 0.01)
    for row in rows.values():
        row.pop("_alpha", None)
    order = ["paper_eps0.01", "scaled_session_eps0.01", "maxscore_eps0.01", "session_eps0.01", "maxscore_session_eps0.01",
             "paper_eps0.001", "scaled_session_eps0.001", "maxscore_eps0.001", "session_eps0.001", "maxscore_session_eps0.001", "iso_1.6", "iso_2.0",
             f"iso_capped_{DEPLOYED_ROW}"]
    rows = {k: rows[k] for k in order if k in rows} | {k: v for k, v in rows.items() if k not in order}
    result = {
        "must_show": must_show_summary(rows),
        "protocol": {"calibration": CAL_SUBJECT, "test": TEST_SUBJECT, "coordinates": "world, z up, metres",
                     "joints": list(JOINT_NAMES), "k_in": K_I, "k_pred": K_P, "dt_s": DT, "stride": 1,
                     "phases": [0, 1], "inputs": INPUTS_DOC[args.inputs],
                     "iso_r_meas_m": "5 mm" if args.inputs == "gt" else
                     f"max(5 mm, sqrt(chi2_3({MEAS_CHI2_LEVEL}) lambda_max(C_meas)))"},
        **meta,
        "paper_table_ii": {"iso_1.6": {"per_cell_coverage": 0.9793, "volume_paper_m3": 0.191},
                           "conformal": {"per_cell_coverage": 0.9825, "volume_paper_m3": 0.017}},
        **rows,
        "runtime_s": round(time.perf_counter() - t0, 1),
    }
    out = Path(args.out) if args.out else RESULTS.with_name(f"conformal{INPUTS_SUFFIX[args.inputs]}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    _print_table(rows, meta.get("model", "?"), meta.get("n_test_windows", 0), meta.get("n_test_recordings", 0), args.inputs)
    sys.stdout.write(f"wrote {out} in {result['runtime_s']} s\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
