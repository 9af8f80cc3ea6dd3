"""Run a predictor over a protocol's test windows: per-action MPJPE curves and calibration.

A predictor here is a batched function ``obs [N, K_I, J, 3] m -> (μ [N, K_P, J, 3] m,
Σ [N, K_P, J, 3, 3] m² | None)``; baselines return Σ = None.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from services.motion.cholesky import gaussian_nll, mahalanobis_sq
from services.motion.evaluation.metrics import literature_assembly, mpjpe_per_frame
from services.motion.evaluation.protocols import (
    K_IN, K_PRED, DeploymentActionWindows, LiteratureActionWindows,
)
from services.motion.model import DCTFormer, WorldPredictor

BatchPredictor = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]
_CHUNK = 2048


@dataclass
class ActionResult:
    action: str
    status: str
    windows: int
    mpjpe_mm: np.ndarray  # [K_P] per future frame
    nll: np.ndarray | None = None  # [K_P] nats (metres)
    maha_sq: np.ndarray | None = field(default=None, repr=False)  # flat sample of Mahalanobis²


def model_predictor(model: DCTFormer) -> BatchPredictor:
    """Batched eager predictor (world frame, nominal input covariance = GT inputs)."""
    wrapper = WorldPredictor(model.eval())
    sig2 = model.cfg.nominal_input_sigma_m**2

    def run(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        b, t, j, _ = p.shape
        covs = torch.eye(3).mul(sig2).expand(b, t, j, 3, 3)
        with torch.inference_mode():
            mean, sig = wrapper(p, covs, torch.ones(b, t))
        return mean.numpy(), sig.numpy()

    return run


def _calibration(mean: np.ndarray, sig: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = torch.from_numpy(mean).double()
    chol = torch.linalg.cholesky(torch.from_numpy(sig).double())
    y = torch.from_numpy(target).double()
    return (gaussian_nll(y, m, chol).mean(dim=(0, 2)).numpy(),
            mahalanobis_sq(y, m, chol).numpy().ravel())


def evaluate_literature(
    predictor: BatchPredictor, windows: dict[str, LiteratureActionWindows]
) -> dict[str, ActionResult]:
    """32-joint assembly MPJPE (mm) over the official windows; NLL/Mahalanobis on the 22 joints."""
    from shared.h36m.skeleton import JOINTS_22

    out: dict[str, ActionResult] = {}
    for action, aw in windows.items():
        if aw.status == "missing":
            continue
        mean, sig = predictor(aw.inputs())
        future = aw.windows_mm[:, K_IN : K_IN + K_PRED]
        full = literature_assembly(mean.astype(np.float64) * 1000.0, future)
        res = ActionResult(action, aw.status, len(future), mpjpe_per_frame(full, future))
        if sig is not None:
            res.nll, res.maha_sq = _calibration(mean, sig, future[:, :, list(JOINTS_22)] / 1000.0)
        out[action] = res
    return out


def evaluate_deployment(
    predictor: BatchPredictor, windows: dict[str, DeploymentActionWindows]
) -> dict[str, ActionResult]:
    """13-joint world-frame MPJPE (mm) over every stride-1 window (both phases)."""
    out: dict[str, ActionResult] = {}
    for action, aw in windows.items():
        n = len(aw)
        err = np.zeros(K_PRED)
        nll = np.zeros(K_PRED)
        maha: list[np.ndarray] = []
        has_sig = False
        for i in range(0, n, _CHUNK):
            w = aw.bank.gather(np.arange(i, min(n, i + _CHUNK)))
            mean, sig = predictor(w[:, :K_IN])
            tgt = w[:, K_IN : K_IN + K_PRED]
            err += mpjpe_per_frame(mean.astype(np.float64), tgt.astype(np.float64)) * len(w) * 1000.0
            if sig is not None:
                has_sig = True
                c_nll, c_maha = _calibration(mean, sig, tgt)
                nll += c_nll * len(w)
                maha.append(c_maha[:: max(1, len(c_maha) // 20000)])
        res = ActionResult(action, aw.status, n, err / n)
        if has_sig:
            res.nll, res.maha_sq = nll / n, np.concatenate(maha)
        out[action] = res
    return out


def summarize(results: dict[str, ActionResult]) -> dict[str, np.ndarray]:
    """Per-frame means over the exact actions ('mean11') and all available ('mean13')."""
    exact = [r.mpjpe_mm for r in results.values() if r.status == "exact"]
    avail = [r.mpjpe_mm for r in results.values()]
    return {"mean11": np.mean(exact, 0), "mean13": np.mean(avail, 0),
            "n_exact": np.array(len(exact)), "n_available": np.array(len(avail))}
