"""bench-ood: SLU_mot vs simple OOD baselines on H3.6M (writes bench/results/ood.json).

ID: S5 deployment windows (the test subject) through the simulated triangulation chain; tau of every
detector is its conformal (1 - eps_OOD) quantile on held-out S11 windows (the same for all, so the
false-alarm rates are comparable). OOD sets built from the same S5 windows:
(i) time-shuffled input frames (the vision paper's OOD set), (ii) noisy inputs (extra iid 5 cm
position noise the covariances do not report), (iii) a held-out motion type: S5 played back at 3x
speed (H3.6M has no running; the model trained on all 15 actions, so no real action is held out).
Detectors: SLU (paper formula, folded online path), SLU sketch-space residual, the unsketched dense
low-rank score at the same k (isolates the sketch), ||J||^2 alone, predicted-covariance magnitude
(trace of the predicted Sigma at the reduced step/joints), readout-feature Mahalanobis, and, as a
reference built for the shuffle only, the inputs' von Neumann ratio (how visible the shuffle is at all).
Through the simulated chain (key ``simulated_chain``): the same S5 windows, ID and time-shuffled, rendered by
the embedded pipeline's own 2D + 3D stages (virtual rig, SIMULATED detector at its default noise, stereo
triangulation; ``services/motion/chain_calibration.py``) instead of the training's input simulation, scored
by SLU_mot against the chain-calibrated tau the launcher uses and against the shipped one.
Row ``slu_sentinel``: the same SLU, but over the GT-trained twin of f_mot (``--slu-model`` of the motion
service; models/README.md), with its own basis and tau from the same S11 windows; skipped when absent.
What a miss costs: on separate S5 windows with their real continuation (each OOD set built the same way),
the window miss rate of the motion service's conformal sets (any joint/step outside its sphere), over
all windows and over those each detector passes (``set_window_miss_rate_*``).
Headline false-alarm rates, AUROCs, FPR95 and caught fractions come from every S5 window
(``bench/ood_population.py``: on 1,000 windows the binomial error of a false-alarm rate is ~0.8 points);
the seeded 1,000-window subsample keeps them as ``*_subsample`` keys and gives every other figure.
``python -m bench.bench_ood [--n-test 1000] [--no-population]``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from scipy.stats import rankdata

from bench.ood_population import (
    false_alarms_by_action,
    population_metrics,
    population_scores,
    window_actions,
)
from services.motion.chain_calibration import (
    SimulatedChain,
    decoded_poses,
)
from services.motion.config import DEFAULT_CALIBRATION, MotionSettings
from services.motion.conformal import (
    CalibrationArtefact,
    CalibrationError,
    conformal_radii,
    covered,
    load_calibration,
)
from services.motion.learned_predictor import DEFAULT_MODEL_PATH, load_model
from services.motion.model import WorldPredictor
from services.motion.slu_motion import (
    CAL_SUBJECTS,
    DEFAULT_BASIS_PATH,
    EPS_OOD,
    GGN_SUBJECTS,
    KEPT_DIRECTIONS,
    LANCZOS_STEPS,
    N_CAL,
    N_GGN,
    SENTINEL_BASIS_PATH,
    SENTINEL_MODEL_PATH,
    SKETCH_SIZE,
    TEST_SUBJECTS,
    batches_of,
    build,
    build_slu_scorer,
    calibrate,
    estimated_inputs,
    heldout_training_windows,
    sample_windows,
)
from services.motion.windows import load_sequences
from shared.artefacts import basis_tau_path, chain_tau_path
from shared.ood_threshold import OodThreshold, conformal_quantile
from shared.slu import (
    SluBasis,
    SluScorer,
    build_basis,
    jacobian,
    peak_rss_mb,
    sha256_file,
)

RESULTS = Path(__file__).resolve().parent / "results" / "ood.json"
CACHE = Path(__file__).resolve().parents[1] / "runs" / "slu"
NOISE_M = 0.05
SPEEDUP = 3
FPS = 25.0  # deployment windows (services/motion/windows.py)

Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def auroc(id_scores: np.ndarray, ood_scores: np.ndarray) -> float:
    """P(OOD score > ID score) (Mann-Whitney; ties count 1/2); OOD is the positive class."""
    ranks = rankdata(np.concatenate([id_scores, ood_scores]))
    n0, n1 = len(id_scores), len(ood_scores)
    return float((ranks[n0:].sum() - n1 * (n1 + 1) / 2) / (n0 * n1))


def fpr_at_tpr(id_scores: np.ndarray, ood_scores: np.ndarray, tpr: float = 0.95) -> float:
    thr = np.quantile(ood_scores, 1.0 - tpr)
    return float((id_scores >= thr).mean())


def shuffled(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.stack([w[rng.permutation(w.shape[0])] for w in obs])


def von_neumann_ratio(poses: np.ndarray) -> np.ndarray:
    """Sum of squared frame-to-frame steps over the squared spread about the window mean, [B, K, J, 3] -> [B].

    The classical test of serial independence (von Neumann 1941): ~0 for a smooth trajectory, ~2 for
    an exchangeable (time-shuffled) sequence. A reference row built for the time-shuffle OOD set, not a
    general detector: it shows how much of the shuffle is visible in the inputs at all, against what
    the model-based detectors see through f_mot."""
    steps = np.diff(poses, axis=1)
    spread = poses - poses.mean(axis=1, keepdims=True)
    return np.square(steps).sum(axis=(1, 2, 3)) / np.maximum(np.square(spread).sum(axis=(1, 2, 3)), 1e-30)


def plot_shuffle_by_speed(scores: dict[str, dict[str, np.ndarray]], taus: dict[str, float], speed_bin: np.ndarray,
                          edges: np.ndarray, path: Path, detectors: tuple[str, ...] = ("slu_mot", "von_neumann_ratio")) -> None:
    """Histograms of ID (all S5 windows) vs shuffled windows per source-speed quintile, with tau:
    where SLU_mot misses and whether the inputs show the shuffle at all."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(detectors), 5, figsize=(16, 3.2 * len(detectors)), squeeze=False)
    for row, det in zip(axes, detectors, strict=True):
        idv, shf = scores["id"][det], scores["shuffled"][det]
        lo, hi = np.percentile(np.concatenate([idv, shf]), [0.5, 99.5])
        bins = np.geomspace(max(lo, 1e-6), hi, 40) if lo > 0 else np.linspace(lo, hi, 40)
        for q, ax in enumerate(row):
            o = shf[speed_bin == q]
            ax.hist(idv, bins, alpha=0.5, density=True, label="ID (all)")
            ax.hist(o, bins, alpha=0.5, density=True, label="shuffled")
            ax.axvline(taus[det], color="k", lw=1, ls="--", label="tau")
            if lo > 0:
                ax.set_xscale("log")
            ax.set_title(f"{det}: {edges[q]:.2f}-{edges[q + 1]:.2f} m/s, AUROC {auroc(idv, o):.3f}", fontsize=9)
            ax.tick_params(labelsize=7)
        row[0].legend(fontsize=7)
    fig.suptitle("bench-ood, S5: in-distribution vs time-shuffled windows by source-window mean joint speed")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def ood_sets(obs: np.ndarray, fast_obs: np.ndarray, rng: np.random.Generator, noise_m: float, gen: torch.Generator,
             seeds: tuple[int, int, int, int]) -> dict[str, Inputs]:
    """The ID set and the three OOD sets, as f_mot gets them (through the simulated triangulation), from GT
    windows ``obs`` [B, k_in, J, 3] and ``fast_obs`` (the same source played back faster); ``seeds`` of the
    triangulation noise for (id, shuffled, noisy, fast), ``rng`` shuffles, ``gen`` draws the extra noise."""
    noisy = estimated_inputs(obs, seeds[2])
    return {"id": estimated_inputs(obs, seeds[0]), "shuffled": estimated_inputs(shuffled(obs, rng), seeds[1]),
            "heldout_fast3x": estimated_inputs(fast_obs, seeds[3]),
            "noisy": (noisy[0] + noise_m * torch.randn(noisy[0].shape, generator=gen), noisy[1], noisy[2])}


def future_sets(long: np.ndarray, k_in: int, speedup: int, rng: np.random.Generator, noise_m: float,
                gen: torch.Generator) -> dict[str, tuple[Inputs, np.ndarray]]:
    """Windows with their real continuation, for the set-coverage check: long GT windows
    [B, (k_in + K_P) * speedup, J, 3] -> per set (inputs as f_mot gets them, GT future [B, K_P, J, 3]).
    A shuffled window keeps the future of its source window: where the person really was next."""
    normal = long[:, -(long.shape[1] // speedup):]
    fast = np.ascontiguousarray(long[:, ::speedup])
    fut = normal[:, k_in:]
    sets = ood_sets(np.ascontiguousarray(normal[:, :k_in]), np.ascontiguousarray(fast[:, :k_in]), rng, noise_m, gen,
                    (41, 42, 43, 44))
    return {name: (x, fast[:, k_in:] if name == "heldout_fast3x" else fut) for name, x in sets.items()}


def window_misses(wp: Callable[..., tuple[torch.Tensor, torch.Tensor]], art: CalibrationArtefact, x: Inputs,
                  future: np.ndarray) -> np.ndarray:
    """Per window: does the occupancy (the service's conformal spheres) miss the real future anywhere
    (any joint, any step)? [B] bool. The deployed calibration bounds this at eps for ID windows."""
    out = []
    with torch.no_grad():
        for lo in range(0, int(x[0].shape[0]), 256):
            mu, sig = wp(*(t[lo:lo + 256] for t in x))
            radii = conformal_radii(sig.numpy(), art)
            out.append(~covered(future[lo:lo + 256], mu.double().numpy(), radii).all(axis=(1, 2)))
    return np.concatenate(out)


def through_chain(chain: SimulatedChain, obs: np.ndarray, rng: np.random.Generator, shuffle: bool,
                  id_offset: int) -> tuple[Inputs, np.ndarray, np.ndarray]:
    """GT windows [B, K, J, 3] (optionally time-shuffled) -> the all-valid windows as the live motion service
    gets them from the simulated chain, placed at the cell's replay spot (last hip centre at x = 2 m):
    (inputs, indices of the kept windows, their placement offsets [n, 3] m, to place a future alike)."""
    poses, covs, kept, offsets = [], [], [], []
    max_var = MotionSettings().max_joint_var_m2  # the motion service's validity bound
    for i, w in enumerate(obs):
        w = w[rng.permutation(w.shape[0])] if shuffle else w
        offset = np.array([2.0, 0.0, 0.0]) - np.r_[w[-1, [7, 8], :2].mean(axis=0), 0.0]
        joints, cov, ok = decoded_poses(chain.pose_stream(w + offset, id_offset + i, i * 100), max_var)
        if ok.all():
            poses.append(joints)
            covs.append(cov)
            kept.append(i)
            offsets.append(offset)
    p = torch.as_tensor(np.stack(poses), dtype=torch.float32)
    return ((p, torch.as_tensor(np.stack(covs), dtype=torch.float32), torch.ones(p.shape[:2])),
            np.asarray(kept), np.stack(offsets))


def ensure_artefacts(model_path: Path, basis_path: Path, rebuild: bool) -> None:
    """Build + calibrate the shipped SLU_mot artefacts if absent or made for another model."""
    ok = basis_path.is_file() and not rebuild
    if ok:
        meta = SluBasis.load(basis_path).hyper
        ok = meta.get("motion_model_sha256") == sha256_file(model_path)
    tau_file = basis_tau_path(basis_path)
    if not ok:
        print(f"building SLU_mot basis {basis_path} for {model_path} (offline, once)")
        build(model_path, basis_path, n=N_GGN, k=LANCZOS_STEPS, s=SKETCH_SIZE, seed=0, kept=KEPT_DIRECTIONS)
    if not ok or not tau_file.is_file():
        calibrate(model_path, basis_path, tau_file, n=N_CAL, seed=0)


def latency_ms(fn: Callable[[np.ndarray, np.ndarray], float], poses: np.ndarray, covs: np.ndarray) -> dict[str, float]:
    for i in range(5):
        fn(poses[i], covs[i])
    ts = []
    for i in range(len(poses)):
        t0 = time.perf_counter()
        fn(poses[i], covs[i])
        ts.append(1e3 * (time.perf_counter() - t0))
    return {"p50": float(np.percentile(ts, 50)), "p99": float(np.percentile(ts, 99))}


def detector_latencies(model_path: Path, basis_path: Path, lp: np.ndarray, lc: np.ndarray, mu: np.ndarray,
                       prec: np.ndarray, sentinel: tuple[Path, Path] | None = None) -> dict[str, dict[str, float]]:
    """Per-window latency of the online detectors (one thread), p50/p99 over the given windows."""
    torch.set_num_threads(1)
    extra = {"slu_sentinel": latency_ms(build_slu_scorer(*sentinel), lp, lc)} if sentinel else {}
    online = build_slu_scorer(model_path, basis_path)
    rm, sketched = online.model, online.scorer
    wp = WorldPredictor(load_model(model_path)).eval()
    step, sel, k_in = rm.step, list(rm.joints), lp.shape[1]

    def cov_trace_online(p: np.ndarray, c: np.ndarray) -> float:
        with torch.inference_mode():
            _, sig = wp(torch.from_numpy(p).float()[None], torch.from_numpy(c).float()[None], torch.ones(1, k_in))
        return float(torch.diagonal(sig[0, step, sel], dim1=-2, dim2=-1).sum())

    def maha_online(p: np.ndarray, c: np.ndarray) -> float:
        with torch.inference_mode():
            b = rm.prepare(torch.from_numpy(p).float()[None], torch.from_numpy(c).float()[None], torch.ones(1, k_in))
        d = rm.readout_features(b[0]).double().numpy()[0] - mu
        return float(d @ prec @ d)

    def sketch_online(p: np.ndarray, c: np.ndarray) -> float:
        with torch.inference_mode():
            b = rm.prepare(torch.from_numpy(p).float()[None], torch.from_numpy(c).float()[None], torch.ones(1, k_in))
        return float(sketched.score_jacobian(jacobian(rm, b), "sketch")[0])

    return {"slu_mot": latency_ms(online, lp, lc), "slu_mot_sketch_path": latency_ms(sketch_online, lp[:50], lc[:50]),
            "cov_trace": latency_ms(cov_trace_online, lp, lc), "mahalanobis": latency_ms(maha_online, lp, lc), **extra}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path(os.environ.get("HRC_MOTION_MODEL_PATH") or DEFAULT_MODEL_PATH))
    ap.add_argument("--basis", type=Path, default=DEFAULT_BASIS_PATH)
    ap.add_argument("--n-test", type=int, default=1000, help="S5 windows per set (seeded subsample)")
    ap.add_argument("--n-cal", type=int, default=N_CAL, help="S11 calibration windows")
    ap.add_argument("--rebuild", action="store_true")
    ap.add_argument("--sentinel-model", type=Path, default=SENTINEL_MODEL_PATH,
                    help="GT-trained twin of f_mot for the slu_sentinel row (skipped if the file is absent)")
    ap.add_argument("--sentinel-basis", type=Path, default=SENTINEL_BASIS_PATH)
    ap.add_argument("--calibration", type=Path, default=Path(DEFAULT_CALIBRATION),
                    help="conformal set artefact for the set-coverage check (the motion service's default)")
    ap.add_argument("--no-population", dest="population", action="store_false",
                    help="skip the pass over every S5 window (headline figures then come from the subsample)")
    ap.add_argument("--population-seed", type=int, default=100,
                    help="seed of the every-window pass (input simulation and shuffles; 100 = the headline)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    ensure_artefacts(args.model, args.basis, args.rebuild)
    online = build_slu_scorer(args.model, args.basis)
    basis = online.scorer.basis
    tau_art = online.tau
    sentinel_paths = (args.sentinel_model, args.sentinel_basis) if args.sentinel_model.is_file() else None
    if sentinel_paths:
        ensure_artefacts(*sentinel_paths, args.rebuild)
        sentinel = build_slu_scorer(*sentinel_paths)
    else:
        print(f"slu_sentinel row skipped: no {args.sentinel_model}")
    core = load_model(args.model)
    rm = online.model
    k_in = core.cfg.k_in

    # ---------------------------------------------------------------- data
    cal_obs = sample_windows(CAL_SUBJECTS, args.n_cal, 0 + 7, k_in)  # = calibrate()'s windows
    cal = estimated_inputs(cal_obs, 0 + 7)
    long = sample_windows(TEST_SUBJECTS, args.n_test, 11, k_in * SPEEDUP)
    test_obs = long[:, -k_in:]
    sets = ood_sets(test_obs, np.ascontiguousarray(long[:, ::SPEEDUP]), np.random.default_rng(5), NOISE_M,
                    torch.Generator().manual_seed(25), (21, 22, 23, 24))

    # ---------------------------------------------------------------- detectors
    dense_path = CACHE / f"slu_mot_dense_{sha256_file(args.model)[:12]}_k{basis.hyper['k']}_kept{basis.hyper['k_kept']}.pt"
    if not dense_path.is_file():
        print(f"building the dense (identity-sketch) oracle basis at k={basis.hyper['k']} -> {dense_path}")
        ggn = estimated_inputs(sample_windows(GGN_SUBJECTS, basis.hyper["n_ggn"], basis.hyper["seed"], k_in),
                               basis.hyper["seed"])
        build_basis(rm, batches_of(rm, ggn), k=basis.hyper["k"], s=None, seed=basis.hyper["seed"],
                    kept=basis.hyper["k_kept"], extra={"motion_model_sha256": sha256_file(args.model)}).save(dense_path)
    dense = SluScorer(rm, SluBasis.load(dense_path))
    sketched = online.scorer

    ggn_in = estimated_inputs(sample_windows(GGN_SUBJECTS, 2000, 3, k_in), 3)
    z_train = torch.cat([rm.readout_features(b[0]) for b in batches_of(rm, ggn_in)]).double().numpy()
    mu = z_train.mean(0)
    prec = np.linalg.inv(np.cov(z_train, rowvar=False) + 1e-6 * np.eye(z_train.shape[1]))
    wp = WorldPredictor(core).eval()
    step, sel = rm.step, list(rm.joints)

    def all_scores(x: Inputs, full: bool = True) -> dict[str, np.ndarray]:
        """Every detector's scores [B]. ``full=False`` (the every-window pass): only the rows with an online
        path, SLU through the factored Jacobian (the service's path) instead of the dense one."""
        out: dict[str, list[np.ndarray]] = {}

        def add(name: str, v: torch.Tensor | np.ndarray) -> None:
            out.setdefault(name, []).append(v.double().numpy() if isinstance(v, torch.Tensor) else v)

        size = 128 if full else 256
        for lo in range(0, int(x[0].shape[0]), size):
            xb = tuple(t[lo:lo + size] for t in x)
            batch = rm.prepare(*xb)
            if full:
                jac = jacobian(rm, batch)
                add("slu_mot", sketched.score_jacobian(jac, "paper"))
                add("slu_mot_residual", sketched.score_jacobian(jac, "residual"))
                add("dense_le", dense.score_jacobian(jac, "paper"))
                add("jac_norm", jac.square().sum((1, 2)))
            else:
                add("slu_mot", sketched.score_batch(batch))
            with torch.no_grad():
                _, sig = wp(*xb)
            add("cov_trace", torch.diagonal(sig[:, step, sel], dim1=-2, dim2=-1).sum((1, 2)))
            d = rm.readout_features(batch[0]).double().numpy() - mu
            add("mahalanobis", np.einsum("bi,ij,bj->b", d, prec, d))
            if sentinel_paths:
                sb = sentinel.model.prepare(*xb)
                add("slu_sentinel", sentinel.scorer.score_jacobian(jacobian(sentinel.model, sb), "paper") if full
                    else sentinel.scorer.score_batch(sb))
        res_ = {k: np.concatenate(v) for k, v in out.items()}
        res_["von_neumann_ratio"] = von_neumann_ratio(x[0].double().numpy())
        if full:  # extra row: per-sample normalised paper score (fraction of ||J||^2 outside the data subspace)
            res_["slu_mot_normalised"] = res_["slu_mot"] / np.maximum(res_["jac_norm"], 1e-30)
        return res_

    # Alternative calibration pool (task: exchangeability): training-subject windows outside the GGN subsample.
    train_cal = estimated_inputs(heldout_training_windows(args.n_cal, 31, basis.hyper["n_ggn"], basis.hyper["seed"],
                                                          k_in), 31)
    t0 = time.perf_counter()
    scores = {name: all_scores(x) for name, x in [("cal", cal), ("cal_train", train_cal)] + list(sets.items())}
    score_s = time.perf_counter() - t0

    # ---------------------------------------------------------------- every S5 window (headline figures)
    pop_s = 0.0
    pop: dict[str, dict[str, np.ndarray]] = {}
    if args.population:
        torch.set_num_threads(os.cpu_count() or 1)  # throughput only; latency is timed apart, one thread
        t0 = time.perf_counter()
        test_seqs = load_sequences(TEST_SUBJECTS, "deployment")
        pop = population_scores(lambda x: all_scores(x, full=False), test_seqs, k_in, speedup=SPEEDUP, noise_m=NOISE_M,
                                seed=args.population_seed)
        pop_actions = window_actions(test_seqs, k_in)
        pop_s = time.perf_counter() - t0
        torch.set_num_threads(1)

    # ---------------------------------------------------------------- what a miss costs
    # Do the occupancy sets still hold on the windows a detector lets through? Separate windows with
    # their continuation (the AUROC sets above stay as they were), the service's conformal calibration.
    cov_scores: dict[str, dict[str, np.ndarray]] = {}  # per set, per detector (empty: check skipped)
    cov_miss: dict[str, np.ndarray] = {}  # per set: the sets miss the window's real future
    cov_label = ""
    try:
        art = load_calibration(args.calibration, args.model)
    except CalibrationError as exc:
        print(f"set-coverage check skipped: {exc}")
        art = None
    if art is not None:
        fut_long = sample_windows(TEST_SUBJECTS, args.n_test, 13, (k_in + core.cfg.k_pred) * SPEEDUP)
        fsets = future_sets(fut_long, k_in, SPEEDUP, np.random.default_rng(45), NOISE_M, torch.Generator().manual_seed(46))
        cov_scores = {name: all_scores(x) for name, (x, _) in fsets.items()}
        cov_miss = {name: window_misses(wp, art, x, fut) for name, (x, fut) in fsets.items()}
        cov_label = f"{args.calibration.name} ({art.id}, eps {art.epsilon})"

    # ---------------------------------------------------------------- through the simulated chain
    chain = SimulatedChain("detector", seed=3)
    chain_obs = sample_windows(TEST_SUBJECTS, min(args.n_test, 600), 11, k_in)
    crng = np.random.default_rng(5)
    chain_sets = {name: through_chain(chain, chain_obs, crng, name == "shuffled", 1000 * j)[0]
                  for j, name in enumerate(("id", "shuffled"))}
    chain_scores = {name: np.asarray(sketched.score(*x), dtype=np.float64) for name, x in chain_sets.items()}
    chain_cov: dict[str, np.ndarray] = {}  # do the service's sets hold on ID windows through the chain?
    if art is not None:
        chain_long = sample_windows(TEST_SUBJECTS, min(args.n_test, 600), 13, k_in + core.cfg.k_pred)
        x_c, kept, offs = through_chain(chain, np.ascontiguousarray(chain_long[:, :k_in]), crng, False, 3000)
        chain_cov = {"miss": window_misses(wp, art, x_c, chain_long[kept, k_in:] + offs[:, None, None]),
                     "score": np.asarray(sketched.score(*x_c), dtype=np.float64)}

    # ---------------------------------------------------------------- latency (one window, one thread)
    # in a fresh process that holds only the detectors, as the motion service does: timed in this
    # process (GBs of windows and Jacobians resident) the figures pick up page-fault noise
    lp = cal[0][:200].numpy().astype(np.float64)
    lc = cal[1][:200].numpy().astype(np.float64)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        lat = pool.submit(detector_latencies, args.model, args.basis, lp, lc, mu, prec, sentinel_paths).result()

    # ---------------------------------------------------------------- metrics
    speed = np.linalg.norm(np.diff(test_obs, axis=1), axis=-1).mean(axis=(1, 2)) * FPS  # m/s, GT window
    speed_edges = np.quantile(speed, np.linspace(0.0, 1.0, 6))
    speed_bin = np.clip(np.searchsorted(speed_edges, speed, side="right") - 1, 0, 4)
    res: dict[str, object] = {}
    for det in scores["cal"]:
        tau = conformal_quantile(scores["cal"][det], EPS_OOD)
        idv = scores["id"][det]
        r: dict[str, object] = {"tau": tau, "false_alarm_rate": float((idv > tau).mean())}
        for ood in ("shuffled", "noisy", "heldout_fast3x"):
            o = scores[ood][det]
            key = ood.split("_")[0]
            r[f"auroc_{key}"] = auroc(idv, o)
            r[f"fpr95_{key}"] = fpr_at_tpr(idv, o)
            r[f"tpr_at_tau_{key}"] = float((o > tau).mean())
        # where the shuffled set is missed: AUROC of all ID windows vs the shuffled windows made from
        # each quintile of the source window's mean joint speed (f_mot's detectors miss the slow ones)
        r["auroc_shuffled_by_speed_quintile"] = [auroc(idv, scores["shuffled"][det][speed_bin == q])
                                                 for q in range(5)]
        for name, miss in cov_miss.items():  # window miss rate of the sets on the windows this detector passes
            passed = cov_scores[name][det] <= tau
            r[f"set_window_miss_rate_passed_{name.split('_')[0]}"] = float(miss[passed].mean()) if passed.any() else None
        if det in lat:
            r["latency_ms_p50"] = lat[det]["p50"]
            r["latency_ms_p99"] = lat[det]["p99"]
        res[det] = r
    if pop:  # headline keys: every S5 window; the subsample's figures stay beside them as *_subsample
        taus = {d: float(res[d]["tau"]) for d in pop["id"] if d in res}  # type: ignore[index]
        for det, r in population_metrics(pop, taus, auroc, fpr_at_tpr).items():
            row = res[det]
            for key, v in r.items():
                if key in row:  # type: ignore[operator]
                    row[f"{key}_subsample"] = row[key]  # type: ignore[index]
                row[key] = v  # type: ignore[index]
            row["false_alarm_rate_by_action"] = false_alarms_by_action(pop["id"][det], pop_actions, taus[det])  # type: ignore[index]
    for det, row in res.items():  # which S5 windows a row's headline figures come from
        row["s5_windows"] = "every window" if pop and det in pop["id"] else f"subsample of {args.n_test}"  # type: ignore[index]
    cal_variants = {"s11 (shipped)": scores["cal"]["slu_mot"], "training subjects, outside the GGN subsample":
                    scores["cal_train"]["slu_mot"],
                    "mix s11 + training subjects": np.concatenate([scores["cal"]["slu_mot"], scores["cal_train"]["slu_mot"]])}
    res["slu_mot_calibration_sets"] = {
        name: {"tau": conformal_quantile(v, EPS_OOD), "n_cal": int(v.size),
               "false_alarm_rate_s5": float((scores["id"]["slu_mot"] > conformal_quantile(v, EPS_OOD)).mean()),
               "exceedance_on_s11": float((scores["cal"]["slu_mot"] > conformal_quantile(v, EPS_OOD)).mean()),
               **({"false_alarm_rate_s5_population": float((pop["id"]["slu_mot"] > conformal_quantile(v, EPS_OOD)).mean())}
                  if pop else {})}
        for name, v in cal_variants.items()}
    res["slu_mot_calibration_sets"]["assumptions"] = (  # type: ignore[index]
        "s11: S5 windows exchangeable with windows of another held-out subject (S11, f_mot's validation subject); "
        "training subjects: exchangeable with windows of subjects f_mot was trained on (scores biased low: "
        "the model fits them); mix: S5 exchangeable with the pooled subject population. Chosen a priori: s11; "
        "the S5 figures are reported, never used to choose.")
    if cov_miss:
        res["set_window_miss_rate_all"] = {**{name: float(m.mean()) for name, m in cov_miss.items()},
                                           "calibration": cov_label}
    chain_tau_file = chain_tau_path(args.basis)  # the chain tau of the basis under test (not always the default's)
    tau_chain = OodThreshold.load(chain_tau_file) if chain_tau_file.is_file() else None
    ci, cs = chain_scores["id"], chain_scores["shuffled"]
    chain_res: dict[str, object] = {
        "what": "SLU_mot on S5 windows rendered by the simulated camera + 2D detector (default noise) + triangulation, "
                "all-valid windows only; the live motion service's inputs under make run",
        "n_id": int(ci.size), "n_shuffled": int(cs.size), "auroc_shuffled": auroc(ci, cs),
        "tau_chain": tau_chain.tau if tau_chain else None,
        "false_alarm_rate_tau_chain": float((ci > tau_chain.tau).mean()) if tau_chain else None,
        "tpr_shuffled_tau_chain": float((cs > tau_chain.tau).mean()) if tau_chain else None,
        "tau_training_inputs": tau_art.tau if tau_art else None,
        "false_alarm_rate_tau_training_inputs": float((ci > tau_art.tau).mean()) if tau_art else None,
        "tpr_shuffled_tau_training_inputs": float((cs > tau_art.tau).mean()) if tau_art else None,
    }
    if chain_cov:
        miss, sc_ = chain_cov["miss"], chain_cov["score"]
        chain_res.update({
            "n_coverage_windows": int(miss.size), "set_window_miss_rate_all": float(miss.mean()),
            "set_window_miss_rate_passed_tau_chain": float(miss[sc_ <= tau_chain.tau].mean()) if tau_chain else None,
            "set_window_miss_rate_passed_tau_training_inputs": float(miss[sc_ <= tau_art.tau].mean()) if tau_art else None,
            "coverage": f"ID S5 windows with their real future through the chain; {cov_label}"})
    if sentinel_paths:  # the optional sentinel on the same chain windows, at its own chain tau (if calibrated)
        s_tau_path = chain_tau_path(sentinel_paths[1])
        s_tau = OodThreshold.load(s_tau_path) if s_tau_path.is_file() else None
        si, ss = (np.asarray(sentinel.scorer.score(*chain_sets[n]), dtype=np.float64) for n in ("id", "shuffled"))
        chain_res["slu_sentinel"] = {
            "auroc_shuffled": auroc(si, ss), "tau_chain": s_tau.tau if s_tau else None,
            "false_alarm_rate_tau_chain": float((si > s_tau.tau).mean()) if s_tau else None,
            "tpr_shuffled_tau_chain": float((ss > s_tau.tau).mean()) if s_tau else None,
            "false_alarm_rate_tau_training_inputs": float((si > sentinel.tau.tau).mean()) if sentinel.tau else None}
    res["simulated_chain"] = chain_res
    res["shuffled_speed_quintile_edges_m_s"] = [round(float(x), 4) for x in speed_edges]
    res["slu_mot"]["tau_artefact"] = tau_art.tau if tau_art else None  # type: ignore[index]
    res["slu_mot"]["latency_ms_p50_sketch_path"] = lat["slu_mot_sketch_path"]["p50"]  # type: ignore[index]
    res["slu_mot"]["negative_score_fraction_id"] = float((scores["id"]["slu_mot"] < 0).mean())  # type: ignore[index]
    if sentinel_paths:
        res["slu_sentinel"]["tau_artefact"] = sentinel.tau.tau if sentinel.tau else None  # type: ignore[index]
        res["slu_sentinel"]["network"] = (  # type: ignore[index]
            f"{args.sentinel_model.name} (sha256 {sha256_file(args.sentinel_model)[:12]}): GT-trained twin of f_mot, "
            f"basis {args.sentinel_basis.name}; not the predictor")
    res["sketch_vs_dense_pearson"] = float(np.corrcoef(
        np.concatenate([scores[k]["slu_mot"] for k in sets]), np.concatenate([scores[k]["dense_le"] for k in sets]))[0, 1])
    res["residual_vs_dense_pearson"] = float(np.corrcoef(
        np.concatenate([scores[k]["slu_mot_residual"] for k in sets]),
        np.concatenate([scores[k]["dense_le"] for k in sets]))[0, 1])
    hyper = basis.hyper
    res["basis"] = {k: hyper.get(k) for k in ("p", "k", "k_kept", "s", "n_ggn", "sketch", "seed", "build_seconds",
                                              "peak_rss_mb_during_build", "motion_model")}
    res["basis"]["memory_mb_u_s"] = basis.u_s.size * 4 / 2**20  # type: ignore[index]
    res["basis"]["memory_mb_folded_online"] = online.scorer.a.numel() * 4 / 2**20  # type: ignore[index]
    res["setup"] = {
        "eps_ood": EPS_OOD, "n_cal": len(scores["cal"]["slu_mot"]), "n_test_per_set": int(args.n_test),
        "calibration": f"{CAL_SUBJECTS} windows through simulate_estimated_inputs",
        "id_test": (f"headline keys: every stride-1 {TEST_SUBJECTS} deployment window ({int(pop['id']['slu_mot'].size)}; "
                    f"3x set: {int(pop['heldout_fast3x']['slu_mot'].size)} long windows), bench/ood_population.py; "
                    f"*_subsample keys and every other figure: a seeded subsample of {args.n_test} windows"
                    if pop else f"{TEST_SUBJECTS} seeded subsample of {args.n_test} stride-1 windows (of all S5 windows)"),
        "population_seconds": round(pop_s, 1), "population_seed": args.population_seed,
        "ood_sets": {"shuffled": "input frames randomly permuted", "noisy": f"+{NOISE_M} m iid position noise",
                     "heldout": f"S5 played back {SPEEDUP}x faster (held-out motion type)"},
        "model": str(args.model), "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                                             "torch 1 thread",
        "latency": "fresh spawned process holding only the detectors, torch 1 thread, 200 S11 windows (5 warm-up)",
        "score_seconds": round(score_s, 1), "bench_seconds": round(time.perf_counter() - t_start, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    plot_path = args.out.with_name(args.out.stem + "_scores.png")
    plotted = ("slu_mot", "slu_sentinel", "von_neumann_ratio") if sentinel_paths else ("slu_mot", "von_neumann_ratio")
    plot_shuffle_by_speed(scores, {d: res[d]["tau"] for d in plotted},  # type: ignore[index]
                          speed_bin, speed_edges, plot_path, plotted)

    where = (f"every S5 window ({int(pop['id']['slu_mot'].size)} ID) for the table, a {args.n_test}-window subsample "
             "for the rest" if pop else f"S5 subsample {args.n_test} windows/set")
    print(f"bench-ood ({args.model.name}; {where}, S11 n_cal {res['setup']['n_cal']}, eps_OOD {EPS_OOD})")  # type: ignore[index]
    print(f"{'detector':18s} {'AUROC shuf':>10s} {'AUROC noisy':>11s} {'AUROC 3x':>9s} {'FPR95 shuf':>10s} "
          f"{'false alarm':>11s} {'p50 ms':>7s}  S5 windows")
    for det, r in res.items():
        if not isinstance(r, dict) or "auroc_noisy" not in r:  # detector rows only
            continue
        p50 = r.get("latency_ms_p50")
        print(f"{det:18s} {r['auroc_shuffled']:10.3f} {r['auroc_noisy']:11.3f} {r['auroc_heldout']:9.3f} "
              f"{r['fpr95_shuffled']:10.3f} {r['false_alarm_rate']:11.3f} {'' if p50 is None else f'{p50:7.2f}':>7s}  "
              f"{r['s5_windows']}")
    if pop:
        print(f"the same on the {args.n_test}-window subsample: " + "; ".join(
            f"{det} {r['auroc_shuffled_subsample']:.3f} / {r['false_alarm_rate_subsample']:.3f}"  # type: ignore[index]
            for det, r in res.items() if isinstance(r, dict) and "auroc_shuffled_subsample" in r)
            + " (AUROC shuffled / false alarms)")
    for det in ("slu_mot", "slu_sentinel"):
        if isinstance(by := res.get(det, {}).get("false_alarm_rate_by_action"), dict):  # type: ignore[union-attr]
            print(f"{det} false alarms by S5 action (every window): " + ", ".join(f"{a} {v:.3f}" for a, v in by.items()))
    b = res["basis"]
    print(f"sketched vs dense Pearson {res['sketch_vs_dense_pearson']:.4f} (residual {res['residual_vs_dense_pearson']:.4f}); "
          f"basis p={b['p']} k={b['k']} kept={b['k_kept']} s={b['s']} n={b['n_ggn']} built in {b['build_seconds']} s, "  # type: ignore[index]
          f"peak RSS {b['peak_rss_mb_during_build']} MB; U_S {b['memory_mb_u_s']:.1f} MB")  # type: ignore[index]
    for name, r in res["slu_mot_calibration_sets"].items():  # type: ignore[union-attr]
        if isinstance(r, dict):
            every = r.get("false_alarm_rate_s5_population")
            print(f"SLU_mot tau from {name:45s}: tau {r['tau']:.4g}, false alarms on S5 {r['false_alarm_rate_s5']:.3f} "
                  f"(subsample){'' if every is None else f', {every:.3f} (every window)'}")
    print("AUROC shuffled by source-window speed quintile (edges "
          + ", ".join(f"{x:.2f}" for x in speed_edges) + " m/s): "
          + "; ".join(f"{d} " + " ".join(f"{a:.3f}" for a in res[d]["auroc_shuffled_by_speed_quintile"])  # type: ignore[index]
                      for d in ("slu_mot", "slu_sentinel", "cov_trace", "mahalanobis", "von_neumann_ratio") if d in res))
    if cov_miss:
        print(f"occupancy window miss rate (any joint/step outside its set; {cov_label}): all windows "
              + ", ".join(f"{n} {m.mean():.3f}" for n, m in cov_miss.items()))
        for det in ("slu_mot", "slu_sentinel", "cov_trace", "mahalanobis"):
            if det not in res:
                continue
            print(f"  on the windows {det} passes: " + ", ".join(
                f"{n} {v:.3f}" if (v := res[det].get(f"set_window_miss_rate_passed_{n.split('_')[0]}")) is not None  # type: ignore[attr-defined]
                else f"{n} -" for n in cov_miss))
    sc = chain_res
    if sc["tau_chain"] is not None:
        print(f"through the simulated chain (live inputs; {sc['n_id']} ID / {sc['n_shuffled']} shuffled windows): "
              f"SLU_mot AUROC shuffled {sc['auroc_shuffled']:.3f}; chain tau {sc['tau_chain']:.4g}: false alarms "
              f"{sc['false_alarm_rate_tau_chain']:.3f}, shuffled caught {sc['tpr_shuffled_tau_chain']:.3f}; training-input tau "
              f"{sc['tau_training_inputs']:.4g}: false alarms {sc['false_alarm_rate_tau_training_inputs']:.3f}, caught "
              f"{sc['tpr_shuffled_tau_training_inputs']:.3f}")
        if "n_coverage_windows" in sc:
            print(f"  occupancy window miss rate on {sc['n_coverage_windows']} ID windows through the chain: all "
                  f"{sc['set_window_miss_rate_all']:.4f}, passed at the chain tau "
                  f"{sc['set_window_miss_rate_passed_tau_chain']:.4f}, at the training-input tau "
                  f"{sc['set_window_miss_rate_passed_tau_training_inputs']:.4f}")
    if isinstance(sen := sc.get("slu_sentinel"), dict) and sen["tau_chain"] is not None:
        print(f"  slu_sentinel through the chain: AUROC shuffled {sen['auroc_shuffled']:.3f}; its chain tau "
              f"{sen['tau_chain']:.4g}: false alarms {sen['false_alarm_rate_tau_chain']:.3f}, shuffled caught "
              f"{sen['tpr_shuffled_tau_chain']:.3f}; its training-input tau: false alarms "
              f"{sen['false_alarm_rate_tau_training_inputs']:.3f}")
    print(f"SLU_mot sketch-path p50 {lat['slu_mot_sketch_path']['p50']:.2f} ms (memory-lean, offline use)")
    print(f"wrote {args.out} and {plot_path}")


if __name__ == "__main__":
    main()
