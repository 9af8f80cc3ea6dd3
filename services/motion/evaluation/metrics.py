"""Error and calibration metrics (mm for errors; NLL in nats with metres)."""
from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from shared.h36m.skeleton import DUPLICATE_JOINTS, JOINTS_22

HORIZON_FRAMES = (2, 4, 8, 10)  # 80/160/320/400 ms at 25 fps (1-based future frame)
HORIZON_MS = (80, 160, 320, 400)


def mpjpe_per_frame(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[T] mean over windows and joints of ‖pred - target‖ for [N, T, J, 3]."""
    return np.linalg.norm(pred - target, axis=-1).mean(axis=(0, 2))


def literature_assembly(pred22_mm: np.ndarray, future32_mm: np.ndarray) -> np.ndarray:
    """32-joint prediction [N,T,32,3]: 22 predicted, fixed joints from GT, duplicates from prediction."""
    full = future32_mm.copy()
    full[:, :, list(JOINTS_22)] = pred22_mm
    for dup, src in DUPLICATE_JOINTS.items():
        full[:, :, dup] = full[:, :, src]
    return full


def at_horizons(per_frame: np.ndarray) -> list[float]:
    """Values at 80/160/320/400 ms from a per-future-frame curve."""
    return [float(per_frame[f - 1]) for f in HORIZON_FRAMES]


def chi2_3_coverage(maha_sq: np.ndarray, ks: tuple[float, ...] = (1.0, 2.0, 3.0)) -> dict[str, dict[str, float]]:
    """Empirical vs nominal coverage of the k-σ ellipsoids (3-D: 19.9 / 73.9 / 97.1 %)."""
    out: dict[str, dict[str, float]] = {}
    for k in ks:
        out[f"{k:g}sigma"] = {"empirical": float((maha_sq <= k * k).mean()),
                              "nominal": float(chi2.cdf(k * k, 3))}
    return out
