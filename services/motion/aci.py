"""Adaptive (online) conformal monitor: a drift alarm next to the certified sets, never a set itself.

The certified sets come from an offline calibration (services/motion/conformal.py) and are valid only
while test windows look like calibration windows. Online, the truth of step k of a prediction made at
capture time t arrives k steps later (the measured pose at t + k dt), so each published set can be
scored after the fact. Two signals, both on the normalised score s = max_j ||y_j - c_j|| / r_j (s > 1
is a miss of the certified set):

- realised miss rate of the certified sets over the last ``window`` completed predictions (all steps
  of a prediction, the quantity the max-score calibration bounds by epsilon), tested against epsilon
  with a one-sided binomial test on ``window / k_pred`` effective trials (predictions k_pred steps
  apart share no future frame; neighbours are strongly dependent);
- one adaptive conformal tracker per horizon step (Gibbs & Candes 2021 in quantile-tracking form,
  one per step for delayed feedback as in Dixit et al. 2023): q <- q + gamma (1{s > q} - epsilon).
  Its long-run miss rate is epsilon for any sequence, |mean err - epsilon| <= (q_max + gamma) /
  (gamma T); q well above 1 says the certified radii are currently too small.

The flag raises when either signal fires and clears with hysteresis. It guarantees a long-run average
only and reacts after misses: use it to trigger the ISO 13855 fallback and to report drift (shield
status flag ``aci_drift``), not as certification.
"""
from __future__ import annotations

import functools
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import stats

from shared.keys import ACI_DRIFT

log = logging.getLogger(__name__)
FLAG_NAME = ACI_DRIFT


@functools.lru_cache(maxsize=4096)
def _binom_sf(k: int, n: int, p: float) -> float:
    """P(X > k), X ~ Binomial(n, p); cached: the monitor asks for the same few (k, n) every tick."""
    return float(stats.binom.sf(k, n, p))


class QuantileTracker:
    """Online quantile tracking q_{t+1} = q_t + gamma (err_t - epsilon), err_t = 1{s_t > q_t}."""

    def __init__(self, epsilon: float, gamma: float, q0: float = 1.0) -> None:
        if not 0.0 < epsilon < 1.0 or gamma <= 0.0:
            raise ValueError("need 0 < epsilon < 1 and gamma > 0")
        self.epsilon, self.gamma, self.q = epsilon, gamma, q0
        self.n = 0
        self.errors = 0

    def update(self, score: float) -> bool:
        """Feed one score; returns whether it was a miss of the current threshold."""
        err = bool(score > self.q)
        self.q += self.gamma * (float(err) - self.epsilon)
        self.n += 1
        self.errors += err
        return err

    @property
    def miss_rate(self) -> float:
        return self.errors / self.n if self.n else 0.0


@dataclass(frozen=True)
class MonitorStatus:
    flag: bool
    reason: str  # "" when not flagged
    miss_rate: float  # certified-set miss rate over the recent window of completed predictions
    n_window: int  # completed predictions in that window
    p_value: float  # one-sided binomial p-value of the recent miss count under epsilon
    adaptive_scale: list[float]  # per-step ACI threshold in units of the certified radius
    n_completed: int
    n_unmatched: int  # predictions that expired with steps never observed (not scored)


@dataclass
class _Pending:
    stamp: float
    centers: np.ndarray  # [K, J, 3]
    radii: np.ndarray  # [K, J]
    step_miss: np.ndarray  # [K] bool
    seen: np.ndarray  # [K] bool


class ConformalMonitor:
    """Scores published sets against later measurements and raises a drift flag.

    ``record(stamp, centers, radii)`` for each published prediction (steps 1..K at stamp + k dt);
    ``observe(stamp, pose)`` for each valid measured pose. Both take capture stamps (s)."""

    def __init__(
        self, epsilon: float, k_pred: int, dt: float, *, gamma: float = 0.02, window: int = 1000,
        p_alarm: float = 1e-3, scale_alarm: float = 1.25, scale_clear: float = 1.1, min_window: int | None = None,
    ) -> None:
        if k_pred < 1 or dt <= 0 or window < k_pred or not 0 < p_alarm < 1 or scale_clear > scale_alarm:
            raise ValueError("bad monitor configuration")
        self.epsilon, self.k_pred, self.dt = epsilon, k_pred, dt
        self.window, self.p_alarm = window, p_alarm
        self.scale_alarm, self.scale_clear = scale_alarm, scale_clear
        self.min_window = window // 2 if min_window is None else min_window
        self.trackers = [QuantileTracker(epsilon, gamma) for _ in range(k_pred)]
        self._pending: deque[_Pending] = deque()
        self._recent: deque[bool] = deque(maxlen=window)
        self._misses = 0  # sum(self._recent), kept as it changes (the service checks it every tick)
        self.n_completed = 0
        self.n_unmatched = 0
        self.flag = False
        self.reason = ""

    def record(self, stamp: float, centers: np.ndarray, radii: np.ndarray) -> None:
        c, r = np.asarray(centers, dtype=np.float64), np.asarray(radii, dtype=np.float64)
        if c.shape[0] != self.k_pred or r.shape != c.shape[:2]:
            raise ValueError(f"expected centers [{self.k_pred}, J, 3] and radii [{self.k_pred}, J]")
        if self._pending and stamp <= self._pending[-1].stamp:
            return  # out of order: ignore (the publisher never goes backwards)
        k = self.k_pred
        self._pending.append(_Pending(float(stamp), c, r, np.zeros(k, bool), np.zeros(k, bool)))

    def observe(self, stamp: float, pose: np.ndarray) -> None:
        """Score every pending prediction whose step falls on this capture stamp (within dt/2)."""
        y = np.asarray(pose, dtype=np.float64)
        tol = 0.5 * self.dt
        due = []
        for p in self._pending:
            k = int(round((stamp - p.stamp) / self.dt))
            if 1 <= k <= self.k_pred and abs(stamp - p.stamp - k * self.dt) <= tol and not p.seen[k - 1]:
                due.append((p, k))
        if due:  # all predictions due at this stamp in one pass (the service calls this every tick)
            centers = np.stack([p.centers[k - 1] for p, k in due])  # [M, J, 3]
            radii = np.stack([p.radii[k - 1] for p, k in due])  # [M, J]
            ok = np.isfinite(y).all(-1)[None] & np.isfinite(radii)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.linalg.norm(y[None] - centers, axis=-1) / radii
            s = np.where(ok, np.where(np.isnan(s), np.inf, s), -np.inf).max(axis=1)
            for (p, k), score, any_ok in zip(due, s, ok.any(axis=1), strict=True):
                if any_ok:
                    self._score(p, k, float(score))
        self._retire(stamp)
        self._update_flag()

    def observe_scores(self, stamp: float, step_scores: np.ndarray) -> None:
        """Offline replay: all K normalised step scores of the prediction made at ``stamp`` at once
        (the online delay is ignored; predictions must come in time order)."""
        sc = np.asarray(step_scores, dtype=np.float64)
        if sc.shape != (self.k_pred,):
            raise ValueError(f"expected {self.k_pred} step scores")
        p = _Pending(float(stamp), np.empty(0), np.empty(0), np.zeros(self.k_pred, bool), np.zeros(self.k_pred, bool))
        for k in range(1, self.k_pred + 1):
            if np.isfinite(sc[k - 1]):
                self._score(p, k, float(sc[k - 1]))
        if p.seen.all():
            self._complete(bool(p.step_miss.any()))
        else:
            self.n_unmatched += 1
        self._update_flag()

    def _score(self, p: _Pending, k: int, score: float) -> None:
        self.trackers[k - 1].update(score)
        p.seen[k - 1] = True
        p.step_miss[k - 1] = score > 1.0

    def _retire(self, now: float) -> None:
        horizon = self.k_pred * self.dt + 0.5 * self.dt
        while self._pending and (self._pending[0].seen.all() or now - self._pending[0].stamp > horizon):
            p = self._pending.popleft()
            if p.seen.all():
                self._complete(bool(p.step_miss.any()))
            else:
                self.n_unmatched += 1

    def _complete(self, miss: bool) -> None:
        if len(self._recent) == self._recent.maxlen:
            self._misses -= self._recent[0]
        self._recent.append(miss)
        self._misses += miss
        self.n_completed += 1

    def _p_value(self) -> tuple[float, float, int]:
        n = len(self._recent)
        if n == 0:
            return 0.0, 1.0, 0
        misses = self._misses
        n_eff = max(n // self.k_pred, 1)
        m_eff = math.ceil(misses / self.k_pred)  # a burst of overlapping misses counts about once per k_pred
        return misses / n, _binom_sf(m_eff - 1, n_eff, self.epsilon), n

    def _update_flag(self) -> None:
        rate, p, n = self._p_value()
        scale = max(t.q for t in self.trackers)
        rate_bad = n >= self.min_window and p < self.p_alarm
        scale_bad = all(t.n >= self.min_window for t in self.trackers) and scale > self.scale_alarm
        if not self.flag and (rate_bad or scale_bad):
            self.flag = True
            self.reason = (f"certified miss rate {rate:.4f} > epsilon {self.epsilon:g} (p={p:.1e})" if rate_bad
                           else f"adaptive threshold {scale:.2f} x certified radius")
            log.warning("conformal drift: %s", self.reason)
        elif self.flag and not rate_bad and scale < self.scale_clear and p > 10 * self.p_alarm:
            self.flag = False
            self.reason = ""
            log.info("conformal drift cleared (miss rate %.4f, scale %.2f)", rate, scale)

    def status(self) -> MonitorStatus:
        rate, p, n = self._p_value()
        return MonitorStatus(self.flag, self.reason, rate, n, p, [t.q for t in self.trackers],
                             self.n_completed, self.n_unmatched)

    @property
    def flags(self) -> list[str]:
        """For a status message's ``flags`` list."""
        return [FLAG_NAME] if self.flag else []
