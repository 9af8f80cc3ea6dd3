"""Reachable sets of a human joint under a speed bound (ISO 13855 and the time-continuous extension).

Used by the motion service (ISO 13855 occupancy) and the shield (growing sets between steps and past
the horizon), so the formula lives once. v_max is configuration: 1.6 m/s is ISO 13855's walking speed
and reproduces the paper; 2.0 m/s (hand/arm speed) is the safe deployment default."""
from __future__ import annotations

import numpy as np

ISO13855_WALKING_SPEED = 1.6  # m/s, ISO 13855:2010
DEPLOYMENT_SPEED = 2.0  # m/s, hand/arm approach speed used by SaRA and the authors' later code


def iso13855_radii(t_offsets: np.ndarray, r_meas: np.ndarray | float, v_max: float) -> np.ndarray:
    """ISO 13855 constant-speed set radius r(t) = r_meas + v_max * t for each offset.

    ``t_offsets`` [S] s from the capture time; ``r_meas`` [J] (or scalar) measurement radius (m).
    Returns [S, J] (or [S])."""
    t = np.asarray(t_offsets, dtype=float)
    if (t < 0).any():
        raise ValueError("offsets must be non-negative")
    return np.add.outer(v_max * t, np.asarray(r_meas, dtype=float))


def grow_radius_at(t: float, t_offsets: np.ndarray, radii: np.ndarray, valid: np.ndarray, v_max: float) -> np.ndarray | None:
    """Paper Sec. III-C: the set at any t >= 0 is the set of the latest valid step t_k <= t grown by
    (t - t_k) v_max. Returns [J] radii and uses ``radii[k]`` [S, J]; None if no valid step precedes t."""
    idx = np.nonzero(np.asarray(valid) & (np.asarray(t_offsets) <= t))[0]
    if idx.size == 0:
        return None
    k = idx[-1]
    return radii[k] + (t - t_offsets[k]) * v_max


def interval_cover(
    t_a: float, t_b: float, t_offsets: np.ndarray, centers: np.ndarray, radii: np.ndarray,
    valid: np.ndarray, v_max: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Balls (centre [J, 3], radius [J]) containing every position the joints can take in [t_a, t_b].

    Takes the latest valid step k with t_k <= t_a and grows it to t_b (sound under the speed bound;
    the tighter lens construction of shield.md is an optimisation). None if no valid step precedes
    t_a: the caller must fall back to a worst-case set."""
    if t_b < t_a:
        raise ValueError("interval end before start")
    idx = np.nonzero(np.asarray(valid) & (np.asarray(t_offsets) <= t_a))[0]
    if idx.size == 0:
        return None
    k = idx[-1]
    return centers[k], radii[k] + (t_b - t_offsets[k]) * v_max


def interval_covers(
    t_a: np.ndarray, t_b: np.ndarray, t_offsets: np.ndarray, centers: np.ndarray, radii: np.ndarray,
    valid: np.ndarray, v_max: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`interval_cover` for many intervals at once (``t_a``, ``t_b`` [I]): centres [I, ...],
    radii [I, ...]. None if some interval has no valid step at or before its start."""
    t_a, t_b = np.asarray(t_a, dtype=float), np.asarray(t_b, dtype=float)
    if (t_b < t_a).any():
        raise ValueError("interval end before start")
    steps = np.nonzero(np.asarray(valid))[0]
    if steps.size == 0:
        return None
    pos = np.searchsorted(np.asarray(t_offsets)[steps], t_a, side="right") - 1
    if (pos < 0).any():
        return None
    k = steps[pos]
    grow = (t_b - np.asarray(t_offsets)[k]) * v_max
    return centers[k], radii[k] + grow.reshape(grow.shape + (1,) * (radii.ndim - 1))
