"""The split-conformal quantile (paper Sec. III-C and III-D), shared by sets and OOD thresholds.

Of n exchangeable scores, the ceil((1 - eps)(n + 1))-th smallest bounds a fresh one with probability
>= 1 - eps. The motion service's sphere sets (services/motion/conformal.py) and every OOD threshold tau
(shared/ood_threshold.py: SLU_mot in motion, SLU_2D in pose2d) use this one rule.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np


class CalibrationError(ValueError):
    """Calibration impossible (too few scores) or an artefact that does not verify."""


def conformal_rank(n: int, eps: float) -> int:
    """1-based rank ceil((1 - eps)(n + 1)) of the conformal quantile among n scores.

    Raises CalibrationError when the rank exceeds n (the set would have to be unbounded)."""
    if not 0.0 < eps < 1.0:
        raise ValueError(f"epsilon must be in (0, 1), got {eps}")
    # Exact rational arithmetic on the given float: (1 - 0.01) * 100 is 99.00000000000001 in floats.
    k = math.ceil((1 - Fraction(eps)) * (n + 1))
    if k > n:
        raise CalibrationError(
            f"{n} calibration scores are too few for epsilon={eps}: need at least "
            f"{math.ceil((1 - Fraction(eps)) / Fraction(eps))}"
        )
    return max(k, 1)


def conformal_quantile(scores: np.ndarray, eps: float) -> float:
    """The ceil((1 - eps)(n + 1))-th smallest score (finite-sample corrected split conformal)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    s = s[~np.isnan(s)]  # NaN marks "not in this cell/bin"; +inf stays (a miss: conservative)
    k = conformal_rank(int(s.size), eps)
    return float(np.partition(s, k - 1)[k - 1])
