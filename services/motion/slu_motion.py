"""SLU_mot artefacts and the motion service's online hook (paper Sec. III-D, Algorithm 1 line 13).

Offline: ``python -m services.motion.slu_motion build`` runs sketched Lanczos on the GGN of the
reduced motion model over a deterministic training subsample (S1, S6-S9) and caches U_S + sketch
seeds as ``models/slu_mot.pt`` (+ ``.json`` hyper-parameters; ``--k`` Lanczos steps, ``--kept`` top
directions kept: ``--k 500 --kept 90`` made the optional, better-converged ``models/slu_mot_l500.pt``);
``... calibrate`` sets tau_mot as the conformal (1 - eps_OOD) quantile on held-out S11 windows
(``models/slu_mot_tau.json``).
Inputs of both are the deployment-protocol windows (world frame, z up, 13 joints) passed through
the training's simulated triangulation (``simulate_estimated_inputs``), i.e. what f_mot sees live.

Online: ``build_slu_scorer(model_path, artefact_path)(H poses, H covs) -> float``; the motion service
loads it with ``--slu services.motion.slu_motion:slu_from_settings`` and takes tau_mot from the
scorer's ``tau`` (the calibrated ``<stem>_tau.json``, or ``--slu-tau``) unless ``--tau-mot`` is given.
The launcher gives the simulated pipeline the tau calibrated on that chain (chain_calibration.py).

Which network: by default f_mot itself (the paper). Optionally a *sentinel*: a twin of f_mot trained on
GT inputs only (``python -m services.motion.training --profile sentinel --stage 1``), which never
predicts; its SLU reacts to time-shuffled windows that the noise-robust f_mot has learnt to ignore
(``--slu-model models/motion_sentinel_j13.pt --slu-artefact models/slu_sentinel.pt``; build its
artefacts with ``all --model models/motion_sentinel_j13.pt --out models/slu_sentinel.pt``).
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.motion.config import DEFAULT_SLU_BASIS
from services.motion.learned_predictor import DEFAULT_MODEL_PATH, MODELS_DIR, load_model
from services.motion.model import DCTFormer
from services.motion.reduced_model import MotionReducedModel
from services.motion.training.estimated_inputs import simulate_estimated_inputs
from services.motion.windows import WindowBank, load_sequences
from shared.artefacts import basis_tau_path, update_manifest
from shared.ood_threshold import OodThreshold, calibrate_threshold
from shared.slu import SluBasis, SluScorer, build_basis, sha256_file

log = logging.getLogger(__name__)
DEFAULT_BASIS_PATH = DEFAULT_SLU_BASIS
DEFAULT_TAU_PATH = MODELS_DIR / "slu_mot_tau.json"
SENTINEL_MODEL_PATH = MODELS_DIR / "motion_sentinel_j13.pt"
SENTINEL_BASIS_PATH = MODELS_DIR / "slu_sentinel.pt"
GGN_SUBJECTS = ("S1", "S6", "S7", "S8", "S9")
CAL_SUBJECTS = ("S11",)
TEST_SUBJECTS = ("S5",)
EPS_OOD = 0.05
# Basis hyper-parameters of the shipped slu_mot.pt (the CLI's and bench_ood's defaults). The online cost grows
# with the kept directions (p x kept per window), not with the Lanczos steps; more steps than kept directions
# converge the kept Ritz vectors better (plain Lanczos without re-orthogonalisation converges them slowly):
# slu_mot_l500.pt is 500 steps / 90 kept (models/README.md, SLU_mot).
LANCZOS_STEPS = 100
KEPT_DIRECTIONS = 90
SKETCH_SIZE = 10000
N_GGN = 2000
N_CAL = 2000  # S11 windows for tau_mot


# --------------------------------------------------------------------------- data
def sample_windows(subjects: tuple[str, ...], n: int, seed: int, length: int = 50,
                   data_dir: str | None = None) -> np.ndarray:
    """n stride-1 deployment windows [n, length, 13, 3] (seeded, without replacement)."""
    bank = WindowBank(load_sequences(subjects, "deployment", data_dir=data_dir), length)
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(bank), size=min(n, len(bank)), replace=False))
    return bank.gather(idx)


def heldout_training_windows(n: int, seed: int, n_ggn: int, ggn_seed: int, length: int = 50,
                             data_dir: str | None = None) -> np.ndarray:
    """n windows of the GGN subjects (f_mot's training subjects) outside the GGN subsample drawn by
    ``sample_windows(GGN_SUBJECTS, n_ggn, ggn_seed)``: disjoint from the basis data, but seen by f_mot's
    training (an alternative calibration set; bench_ood reports it beside the S11 one)."""
    bank = WindowBank(load_sequences(GGN_SUBJECTS, "deployment", data_dir=data_dir), length)
    used = np.random.default_rng(ggn_seed).choice(len(bank), size=min(n_ggn, len(bank)), replace=False)
    free = np.setdiff1d(np.arange(len(bank)), used)
    idx = np.sort(np.random.default_rng(seed).choice(free, size=min(n, free.size), replace=False))
    return bank.gather(idx)


def estimated_inputs(obs: np.ndarray, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT windows -> (noisy poses, covs, valid = 1) as the live chain delivers them (Algorithm 1 H)."""
    gen = torch.Generator().manual_seed(seed)
    poses, covs, _ = simulate_estimated_inputs(torch.as_tensor(obs, dtype=torch.float32), gen)
    return poses, covs, torch.ones(poses.shape[:2])


def batches_of(model: MotionReducedModel, inputs: tuple[torch.Tensor, ...], size: int = 256
               ) -> list[tuple[torch.Tensor, ...]]:
    n = int(inputs[0].shape[0])
    return [model.prepare(*(x[lo:lo + size] for x in inputs)) for lo in range(0, n, size)]


def basis_id(basis_path: Path) -> str:
    """The id a tau artefact records for the SLU basis it was calibrated with (name + sha256 prefix)."""
    return f"{basis_path.name}:{sha256_file(basis_path)[:16]}"


# --------------------------------------------------------------------------- offline build
def build(model_path: Path, out: Path, n: int, k: int, s: int | None, seed: int,
          data_dir: str | None = None, progress: bool = True, kept: int | None = None) -> SluBasis:
    core = load_model(model_path)
    rm = MotionReducedModel(core)
    obs = sample_windows(GGN_SUBJECTS, n, seed, core.cfg.k_in, data_dir)
    inputs = estimated_inputs(obs, seed)
    batches = batches_of(rm, inputs)
    extra: dict[str, Any] = {
        "motion_model": str(model_path.name), "motion_model_sha256": sha256_file(model_path),
        "ggn_subjects": list(GGN_SUBJECTS), "ggn_inputs": "simulate_estimated_inputs, valid = 1",
        "reduced_joints": list(rm.joints), "reduced_step": rm.step,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    basis = build_basis(rm, batches, k=k, s=s, seed=seed, kept=kept, progress=progress, extra=extra)
    basis.save(out)
    if out.parent.resolve() == MODELS_DIR.resolve():
        update_manifest([p for p in (out, out.with_suffix(".json")) if p.is_file()])
    return basis


def calibrate(model_path: Path, basis_path: Path, out: Path, n: int, seed: int,
              data_dir: str | None = None, eps: float = EPS_OOD) -> OodThreshold:
    scorer = build_slu_scorer(model_path, basis_path, with_tau=False)
    obs = sample_windows(CAL_SUBJECTS, n, seed + 7, scorer.core.cfg.k_in, data_dir)
    scores = scorer.scorer.score(*estimated_inputs(obs, seed + 7))
    thr = calibrate_threshold(scores, eps, scorer_id=basis_id(basis_path),
                              calibration=f"{','.join(CAL_SUBJECTS)} deployment windows, n={len(scores)}, "
                                          f"simulate_estimated_inputs seed {seed + 7}")
    thr.save(out)
    if out.parent.resolve() == MODELS_DIR.resolve():
        update_manifest([out])
    return thr


# --------------------------------------------------------------------------- online hook
class MotionSluScorer:
    """SLU_mot(H): (H poses [K_I, J, 3] m, H covs [K_I, J, 3, 3] m^2) -> score (paper formula)."""

    def __init__(self, core: DCTFormer, basis: SluBasis, tau: OodThreshold | None = None) -> None:
        self.core = core
        self.model = MotionReducedModel(core)
        self.scorer = SluScorer(self.model, basis)
        self.tau = tau
        self._valid = torch.ones(1, core.cfg.k_in)

    def __call__(self, poses: np.ndarray, covs: np.ndarray) -> float:
        p = torch.from_numpy(np.asarray(poses, dtype=np.float32)).unsqueeze(0)
        c = torch.from_numpy(np.asarray(covs, dtype=np.float32)).unsqueeze(0)
        if not (torch.isfinite(p).all() and torch.isfinite(c).all()):
            return float("nan")  # Algorithm 1 treats NaN as OOD
        with torch.inference_mode():
            batch = self.model.prepare(p, c, self._valid)
            return float(self.scorer.score_factors(self.model.factors(*batch))[0])


def build_slu_scorer(model_path: str | os.PathLike[str] | None = None,
                     artefact_path: str | os.PathLike[str] | None = None,
                     tau_path: str | os.PathLike[str] | None = None, with_tau: bool = True) -> MotionSluScorer:
    """The online SLU_mot callable; checks that the basis was built for this motion model.

    ``with_tau=False`` ignores any tau artefact (calibrate: a rebuilt basis leaves the old tau stale)."""
    mp = Path(model_path or DEFAULT_MODEL_PATH)
    ap = Path(artefact_path or DEFAULT_BASIS_PATH)
    basis = SluBasis.load(ap)
    want = basis.hyper.get("motion_model_sha256")
    if want and want != sha256_file(mp):
        raise ValueError(f"SLU basis {ap} was built for another motion model than {mp}; rebuild it")
    if not with_tau:
        return MotionSluScorer(load_model(mp), basis, None)
    tp = Path(tau_path) if tau_path else basis_tau_path(ap)
    if tau_path and not tp.is_file():
        raise FileNotFoundError(f"tau_mot artefact {tp} does not exist")
    tau = OodThreshold.load(tp) if tp.is_file() else None
    if tau is not None and tau.scorer_id != basis_id(ap):
        raise ValueError(f"tau_mot artefact {tp} was calibrated for scorer {tau.scorer_id}, not {ap.name}; recalibrate it")
    return MotionSluScorer(load_model(mp), basis, tau)


def slu_from_settings(settings: Any) -> MotionSluScorer:
    """Factory for ``MotionSettings.slu``: the network ``settings.slu_model`` (empty: ``settings.model_path``,
    the predictor) + ``settings.slu_artefact`` (env ``HRC_MOTION_SLU_ARTEFACT``); the service takes tau_mot
    from ``scorer.tau`` unless --tau-mot is given."""
    artefact = getattr(settings, "slu_artefact", "") or os.environ.get("HRC_MOTION_SLU_ARTEFACT") or None
    network = getattr(settings, "slu_model", "") or getattr(settings, "model_path", "") or None
    scorer = build_slu_scorer(network, artefact, getattr(settings, "slu_tau", "") or None)
    log.info("SLU_mot linearises %s (%s)", network or DEFAULT_MODEL_PATH,
             "the predictor" if not getattr(settings, "slu_model", "") else "a separate network, not the predictor")
    given = getattr(settings, "tau_mot", None)
    if scorer.tau is None:
        log.warning("SLU_mot: no calibrated tau artefact %s", getattr(settings, "slu_tau", "")
                    or f"next to {artefact or DEFAULT_BASIS_PATH}")
    elif given is not None and given != scorer.tau.tau:
        log.warning("SLU_mot: --tau-mot=%s overrides the calibrated tau=%.6g (%s)", given, scorer.tau.tau,
                    scorer.tau.calibration)
    else:
        log.info("SLU_mot: tau_mot=%.6g from %s (%s)", scorer.tau.tau, scorer.tau.scorer_id, scorer.tau.calibration)
    return scorer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["build", "calibrate", "all"])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL_PATH)
    ap.add_argument("--out", type=Path, default=DEFAULT_BASIS_PATH)
    ap.add_argument("--n", type=int, default=N_GGN, help="GGN training subsample (windows)")
    ap.add_argument("--k", type=int, default=LANCZOS_STEPS, help="Lanczos iterations")
    ap.add_argument("--kept", type=int, default=KEPT_DIRECTIONS,
                    help="Ritz directions kept (the top ones; 0: 0.9 k, the SLU paper's rule)")
    ap.add_argument("--s", type=int, default=SKETCH_SIZE, help="sketch size (0: identity sketch, dense)")
    ap.add_argument("--n-cal", type=int, default=N_CAL, help="S11 calibration windows")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-dir", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(int(os.environ.get("HRC_TORCH_THREADS", "1")))
    if args.what in ("build", "all"):
        build(args.model, args.out, args.n, args.k, args.s or None, args.seed, args.data_dir, kept=args.kept or None)
    if args.what in ("calibrate", "all"):
        tau = calibrate(args.model, args.out, basis_tau_path(args.out), args.n_cal,
                        args.seed, args.data_dir)
        log.info("tau_mot = %.6g (eps_OOD = %.2f, n = %d)", tau.tau, tau.eps_ood, tau.n_cal)


if __name__ == "__main__":
    main()
