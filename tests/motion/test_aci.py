"""Adaptive conformal monitor: the ACI long-run identity on arbitrary sequences, no alarm on
exchangeable streams, an alarm under shift, recovery, and unmatched predictions never scored."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.motion import conformal as cf
from services.motion.aci import FLAG_NAME, ConformalMonitor, QuantileTracker

K, J, DT = 10, 13, 0.04


@given(scores=st.lists(st.floats(0.0, 5.0), min_size=1, max_size=3000),
       eps=st.sampled_from([0.01, 0.05, 0.2]), gamma=st.sampled_from([0.005, 0.05, 0.5]))
@settings(max_examples=60, deadline=None)
def test_aci_long_run_identity_on_any_sequence(scores: list[float], eps: float, gamma: float) -> None:
    """sum(err - eps) = (q_T - q_0) / gamma exactly, and q stays in [min - gamma, max + gamma], so
    |miss rate - eps| <= (range + 2 gamma) / (gamma T) for any (even adversarial) sequence."""
    t = QuantileTracker(eps, gamma, q0=1.0)
    for s in scores:
        t.update(s)
    n = len(scores)
    assert (t.errors - eps * n) == pytest.approx((t.q - 1.0) / gamma, abs=1e-6)
    lo, hi = min(min(scores), 1.0) - gamma, max(max(scores), 1.0) + gamma
    assert lo - 1e-9 <= t.q <= hi + 1e-9
    assert abs(t.miss_rate - eps) <= (hi - lo) / (gamma * n) + 1e-9


class _Stream:
    """Synthetic person + predictor: truth is a smooth random walk; a prediction made at cycle c
    puts step k's centre at truth(c + k) + N(0, (sigma k)^2 I) per joint."""

    def __init__(self, seed: int, n: int) -> None:
        self.rng = np.random.default_rng(seed)
        vel = np.cumsum(self.rng.normal(scale=0.02, size=(n + K + 1, J, 3)), axis=0) * 0.1
        self.truth = np.cumsum(vel, axis=0) * DT

    def prediction(self, c: int, sigma: float) -> np.ndarray:
        k = np.arange(1, K + 1)[:, None, None]
        return self.truth[c + 1:c + K + 1] + self.rng.normal(size=(K, J, 3)) * sigma * k


def _certified_radii(eps: float, sigma: float, seed: int) -> np.ndarray:
    """Max-score calibration on independent synthetic windows with the nominal sigma."""
    rng = np.random.default_rng(seed)
    k = np.arange(1, K + 1)[None, :, None]
    d = np.linalg.norm(rng.normal(size=(4000, K, J, 3)), axis=-1) * sigma * k
    lam = np.broadcast_to((sigma * k) ** 2, d.shape)
    alpha = cf.calibrate_max_score(cf.scores_from_parts(d, lam), eps)
    return alpha * sigma * np.arange(1, K + 1)[:, None]


def _run(monitor: ConformalMonitor, stream: _Stream, radii: np.ndarray, sigmas: np.ndarray, t0: float = 1e9):
    flags = []
    for c, sig in enumerate(sigmas):
        stamp = t0 + c * DT
        monitor.observe(stamp, stream.truth[c])
        monitor.record(stamp, stream.prediction(c, sig), radii)
        flags.append(monitor.flag)
    return np.array(flags)


def test_no_alarm_when_exchangeable_and_miss_rate_near_epsilon() -> None:
    eps, sigma, n = 0.05, 0.01, 4000
    radii = _certified_radii(eps, sigma, seed=1)
    mon = ConformalMonitor(eps, K, DT, window=1500)
    flags = _run(mon, _Stream(2, n), radii, np.full(n, sigma))
    st_ = mon.status()
    assert not flags.any()
    assert st_.n_completed == n - K and st_.n_unmatched == 0
    assert abs(st_.miss_rate - eps) < 0.02
    assert mon.flags == []


def test_alarm_under_shift_and_recovery() -> None:
    eps, sigma = 0.05, 0.01
    radii = _certified_radii(eps, sigma, seed=3)
    sig = np.r_[np.full(2000, sigma), np.full(1200, 1.6 * sigma), np.full(3000, sigma)]
    mon = ConformalMonitor(eps, K, DT, window=800)
    flags = _run(mon, _Stream(4, sig.size), radii, sig)
    assert not flags[:2000].any()
    first = int(np.argmax(flags[2000:]))
    assert flags[2000:3200].any() and first < 600, first  # raised within ~24 s of 25 Hz cycles
    assert mon.status().n_completed > 0
    assert not flags[-500:].any()  # cleared once the data look like calibration again


def test_shift_raises_the_adaptive_scale() -> None:
    eps, sigma = 0.05, 0.01
    radii = _certified_radii(eps, sigma, seed=5)
    mon = ConformalMonitor(eps, K, DT, window=600, p_alarm=1e-300)  # rate test disabled
    flags = _run(mon, _Stream(6, 2000), radii, np.full(2000, 2.0 * sigma))
    assert flags.any() and "adaptive threshold" in mon.status().reason
    assert max(mon.status().adaptive_scale) > 1.25
    assert mon.flags == [FLAG_NAME]


def test_unobserved_predictions_are_never_scored() -> None:
    mon = ConformalMonitor(0.05, K, DT, window=100)
    c = np.zeros((K, J, 3))
    mon.record(0.0, c, np.ones((K, J)))
    mon.observe(5 * DT + 0.001, np.full((J, 3), 100.0))  # only step 5 seen (a miss)
    mon.observe(1.0, np.zeros((J, 3)))  # far later: the first prediction expires
    st_ = mon.status()
    assert st_.n_completed == 0 and st_.n_unmatched == 1 and st_.n_window == 0
    mon.record(2.0, c, np.full((K, J), np.nan))  # invalid radii: skipped, not counted as a miss
    for k in range(1, K + 1):
        mon.observe(2.0 + k * DT, np.zeros((J, 3)))
    assert [t.n for t in mon.trackers] == [0, 0, 0, 0, 1, 0, 0, 0, 0, 0]  # only step 5, once
    with pytest.raises(ValueError):
        mon.record(3.0, c[:5], np.ones((5, J)))


def test_offline_replay_matches_online_counts() -> None:
    """observe_scores (bench replay) and record/observe (service) agree on the window miss rate."""
    eps, sigma, n = 0.05, 0.01, 600
    radii = _certified_radii(eps, sigma, seed=9)
    stream = _Stream(10, n)
    online = ConformalMonitor(eps, K, DT, window=500)
    offline = ConformalMonitor(eps, K, DT, window=500)
    preds = [stream.prediction(c, sigma) for c in range(n)]
    for c in range(n):
        online.observe(c * DT, stream.truth[c])
        online.record(c * DT, preds[c], radii)
    for c in range(n - K):
        scores = (np.linalg.norm(stream.truth[c + 1:c + K + 1] - preds[c], axis=-1) / radii).max(axis=1)
        offline.observe_scores(c * DT, scores)
    assert online.status().n_completed == offline.status().n_completed == n - K
    assert online.status().miss_rate == offline.status().miss_rate
