"""Conformal OOD thresholds: the order statistic and its false-alarm guarantee (Monte Carlo oracle)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from shared.ood_threshold import OodThreshold, calibrate_threshold, conformal_quantile, conformal_rank


def test_rank_and_small_n() -> None:
    assert conformal_rank(19, 0.05) == 19  # ceil(20 * 0.95)
    assert conformal_rank(100, 0.05) == 96  # ceil(101 * 0.95) = ceil(95.95)
    assert conformal_rank(99, 0.05) == 95  # exactly 95: no rounding up past it
    assert math.isinf(conformal_quantile(np.arange(10.0), 0.05))  # n + 1 < 1/eps: no finite tau
    assert conformal_quantile(np.arange(100.0)[::-1], 0.05) == 95.0
    with pytest.raises(ValueError):
        conformal_quantile(np.array([1.0, np.nan]), 0.05)


@pytest.mark.parametrize("law", ["normal", "lognormal", "pareto"])
def test_false_alarm_rate_guarantee(law: str) -> None:
    """Over many calibrations, E[P(fresh ID score > tau)] lies in [eps - 1/(n+1), eps] (any law)."""
    rng = np.random.default_rng(0)
    eps, n, reps, m = 0.05, 200, 2000, 200
    draw = {"normal": rng.standard_normal, "lognormal": lambda size: rng.lognormal(0, 2, size),
            "pareto": lambda size: rng.pareto(1.5, size)}[law]
    cal = draw((reps, n))
    fresh = draw((reps, m))
    taus = np.array([conformal_quantile(c, eps) for c in cal])
    rate = float((fresh > taus[:, None]).mean())
    se = math.sqrt(eps * (1 - eps) / (reps * m)) + 0.003  # binomial + between-calibration spread
    assert eps - 1 / (n + 1) - 3 * se <= rate <= eps + 3 * se


def test_artefact_round_trip_and_nan_is_ood(tmp_path) -> None:  # type: ignore[no-untyped-def]
    scores = np.random.default_rng(1).gamma(2.0, 1.0, 500)
    thr = calibrate_threshold(scores, 0.05, scorer_id="x:1", calibration="gamma draws")
    assert thr.rank == conformal_rank(500, 0.05) and 0.04 <= thr.empirical_exceedance <= 0.05
    path = tmp_path / "tau.json"
    thr.save(path)
    back = OodThreshold.load(path)
    assert back == thr
    assert back.is_ood(float("nan")) and back.is_ood(thr.tau + 1e-9) and not back.is_ood(thr.tau)


def test_service_takes_tau_mot_from_the_scorer_artefact() -> None:
    """--slu without --tau-mot: the calibrated tau of the scorer; an explicit tau overrides; a scorer
    without a calibrated tau is refused (never an uncalibrated gate)."""
    import math
    from types import SimpleNamespace

    import pytest
    from pydantic import ValidationError

    from services.motion.config import MotionSettings
    from services.motion.service import slu_threshold

    spec = "services.motion.slu_motion:slu_from_settings"
    calibrated = SimpleNamespace(tau=SimpleNamespace(tau=12.5))
    assert slu_threshold(MotionSettings(slu=spec), calibrated) == 12.5
    assert slu_threshold(MotionSettings(slu=spec, tau_mot=3.0), calibrated) == 3.0
    assert slu_threshold(MotionSettings(slu=""), None) == math.inf
    with pytest.raises(ValueError, match="calibrated tau"):
        slu_threshold(MotionSettings(slu=spec), SimpleNamespace(tau=None))
    for bad in ({"slu": "no_such_module_xyz:f"}, {"slu": spec, "tau_mot": math.inf}):
        with pytest.raises(ValidationError):
            MotionSettings(**bad)
