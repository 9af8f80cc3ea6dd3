"""OOD thresholds tau as conformal quantiles of in-distribution scores (paper Sec. III-D).

tau is the ceil((n + 1)(1 - eps))-th smallest of n held-out ID scores (disjoint from the GGN
subsample). For a fresh ID score exchangeable with them, P(score > tau) <= eps (split conformal;
Bates et al., Ann. Stat. 2023), and >= eps - 1/(n + 1) without ties. Never hand-set: the artefact
records the calibration set, its size and the scorer it belongs to.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field


class OodThreshold(BaseModel):
    """A calibrated tau (score <= tau is in distribution)."""

    tau: float
    eps_ood: float = Field(gt=0.0, lt=1.0)
    n_cal: int = Field(ge=1)
    rank: int = Field(ge=1, description="1-based order statistic used")
    scorer_id: str = Field(description="which score artefact tau belongs to (name:sha256 prefix)")
    calibration: str = Field(description="what the held-out ID set was")
    empirical_exceedance: float = Field(description="fraction of calibration scores > tau")
    created: str = ""

    def is_ood(self, score: float) -> bool:
        """NaN counts as OOD (never valid by accident)."""
        return not (score <= self.tau)

    def save(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(self.model_dump(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "OodThreshold":
        return cls.model_validate_json(Path(path).read_text())


def conformal_rank(n: int, eps: float) -> int:
    """ceil((n + 1)(1 - eps)); > n means no finite threshold has the guarantee."""
    if n < 1 or not 0.0 < eps < 1.0:
        raise ValueError(f"need n >= 1 and 0 < eps < 1, got n={n}, eps={eps}")
    return int(math.ceil((n + 1) * (1.0 - eps) - 1e-12))


def conformal_quantile(scores: np.ndarray, eps: float) -> float:
    """The conformal (1 - eps) quantile of ID scores (+inf when n is too small for eps)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    if not np.isfinite(s).all():
        raise ValueError("calibration scores must be finite")
    r = conformal_rank(s.size, eps)
    if r > s.size:
        return math.inf
    return float(np.sort(s)[r - 1])


def calibrate_threshold(scores: np.ndarray, eps: float, *, scorer_id: str, calibration: str) -> OodThreshold:
    s = np.asarray(scores, dtype=np.float64).ravel()
    tau = conformal_quantile(s, eps)
    return OodThreshold(tau=tau, eps_ood=eps, n_cal=int(s.size), rank=conformal_rank(s.size, eps),
                        scorer_id=scorer_id, calibration=calibration,
                        empirical_exceedance=float((s > tau).mean()), created=time.strftime("%Y-%m-%dT%H:%M:%S"))
