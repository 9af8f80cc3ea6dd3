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

from shared.conformal_quantile import CalibrationError
from shared.conformal_quantile import conformal_quantile as _sets_quantile
from shared.conformal_quantile import conformal_rank as _sets_rank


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


def conformal_quantile(scores: np.ndarray, eps: float) -> float:
    """The conformal (1 - eps) quantile of ID scores (+inf when n is too small for eps); the order
    statistic itself is shared/conformal_quantile.py's, shared with the sphere sets."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    if not np.isfinite(s).all():
        raise ValueError("calibration scores must be finite")
    try:
        return _sets_quantile(s, eps)
    except CalibrationError:
        return math.inf


def conformal_rank(n: int, eps: float) -> int:
    """1-based rank of the conformal quantile; n + 1 when no finite threshold has the guarantee."""
    try:
        return _sets_rank(n, eps)
    except CalibrationError:
        return n + 1


def calibrate_threshold(scores: np.ndarray, eps: float, *, scorer_id: str, calibration: str) -> OodThreshold:
    s = np.asarray(scores, dtype=np.float64).ravel()
    tau = conformal_quantile(s, eps)
    return OodThreshold(tau=tau, eps_ood=eps, n_cal=int(s.size), rank=conformal_rank(s.size, eps),
                        scorer_id=scorer_id, calibration=calibration,
                        empirical_exceedance=float((s > tau).mean()), created=time.strftime("%Y-%m-%dT%H:%M:%S"))
