"""The intended motion: a nominal joint trajectory q_d(s) of the task, traversed with a time scaling s(t).

As in SARA shield, the robot never leaves the path: speed is the path velocity sdot in [0, 1]
(1 = nominal speed) and braking lowers sdot to 0 along the same path, so the failsafe plan is a
prefix of the path. The nominal path is a loop of rest-to-rest quintic (minimum-jerk) segments
between joint waypoints; each segment's duration is the shortest that keeps the nominal peak
speed / acceleration / jerk within the planning limits (peak factors of the quintic blend
10 t^3 - 15 t^4 + 6 t^5: 1.875, 5.7735, 60)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Peak |d^k/dtau^k| of the quintic blend on [0, 1] for k = 1, 2, 3.
_PEAK_V, _PEAK_A, _PEAK_J = 1.875, 10.0 / np.sqrt(3.0), 60.0


@dataclass(frozen=True)
class NominalPath:
    """Loop through ``waypoints`` [M, dof] (rad); segment m goes from waypoint m to m+1 (mod M) in
    ``durations[m]`` s of nominal time."""

    waypoints: np.ndarray
    durations: np.ndarray

    @classmethod
    def through(cls, waypoints: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, dwell_s: float = 0.0) -> "NominalPath":
        """Shortest durations within nominal limits v, a, j (per joint); ``dwell_s`` pauses at each waypoint."""
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[0] < 2:
            raise ValueError("need at least two waypoints [M, dof]")
        d = np.abs(np.roll(w, -1, axis=0) - w)
        t = np.max(np.stack([_PEAK_V * d / v, np.sqrt(_PEAK_A * d / a), np.cbrt(_PEAK_J * d / j)]), axis=(0, 2))
        if dwell_s > 0:  # a dwell is a zero-length segment: repeat each waypoint
            w = np.repeat(w, 2, axis=0)
            t = np.stack([np.full_like(t, dwell_s), t], axis=1).ravel()
        return cls(w, np.maximum(t, 1e-3))

    @property
    def period(self) -> float:
        return float(self.durations.sum())

    def evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """q_d, q_d', q_d'', q_d''' at nominal times s [N] (derivatives w.r.t. s): four [N, dof]."""
        s = np.mod(np.asarray(s, dtype=float), self.period)
        ends = np.cumsum(self.durations)
        m = np.minimum(np.searchsorted(ends, s, side="right"), len(self.durations) - 1)
        start = ends[m] - self.durations[m]
        T = self.durations[m]
        x = np.clip((s - start) / T, 0.0, 1.0)
        q0 = self.waypoints[m]
        dq = np.roll(self.waypoints, -1, axis=0)[m] - q0
        b0 = x**3 * (10 - 15 * x + 6 * x**2)
        b1 = 30 * x**2 * (1 - x) ** 2 / T
        b2 = 60 * x * (1 - x) * (1 - 2 * x) / T**2
        b3 = 60 * (1 - 6 * x + 6 * x**2) / T**3
        return (q0 + b0[:, None] * dq, b1[:, None] * dq, b2[:, None] * dq, b3[:, None] * dq)


def pick_and_place_path(v: np.ndarray, a: np.ndarray, j: np.ndarray, dwell_s: float = 0.2) -> NominalPath:
    """The simulated robot's task: pick at the robot's left (+y), place at its right (-y), passing a
    ready pose in front (+x, where people approach from in the simulated scenarios).

    Joint waypoints (rad) inside the Panda limits; pick/place TCP about 0.55 m from the base at
    0.2 m height, the ready pose's TCP at (0.31, 0, 0.49)."""
    ready = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    pick = [1.3, 0.35, 0.0, -2.0, 0.0, 2.35, 0.785]
    place = [-1.3, 0.35, 0.0, -2.0, 0.0, 2.35, 0.785]
    return NominalPath.through(np.array([ready, pick, ready, place]), v, a, j, dwell_s)
