"""Robot geometry as capsules in the robot base frame (phase 1: the static workspace envelope).

A static envelope that contains every configuration the robot can take during its task is a sound
robot set for every time interval, so the separation check needs no kinematics. The kinematic model
(issue 7) replaces it with per-interval swept link capsules behind the same :class:`RobotCapsules`."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shared.config import parse_floats


@dataclass(frozen=True)
class RobotCapsules:
    """L capsules: segment starts ``a`` [L, 3], ends ``b`` [L, 3] (m, robot base frame), radii ``r`` [L] (m)."""

    a: np.ndarray
    b: np.ndarray
    r: np.ndarray

    def __post_init__(self) -> None:
        n = self.r.shape[0]
        if self.a.shape != (n, 3) or self.b.shape != (n, 3) or self.r.shape != (n,):
            raise ValueError(f"capsule arrays have shapes {self.a.shape}, {self.b.shape}, {self.r.shape}")
        if not (np.isfinite(self.a).all() and np.isfinite(self.b).all() and np.isfinite(self.r).all()):
            raise ValueError("capsule values must be finite")
        if (self.r < 0).any():
            raise ValueError("capsule radius must be >= 0")


def parse_workspace(specs: Sequence[str]) -> RobotCapsules:
    """Capsules from strings 'ax ay az bx by bz r' (metres); refuses anything else at start-up."""
    rows = [parse_floats(spec, 7, "workspace capsule", "'ax ay az bx by bz r'") for spec in specs]
    if not rows:
        raise ValueError("workspace needs at least one capsule")
    m = np.asarray(rows, dtype=float)
    return RobotCapsules(a=m[:, 0:3].copy(), b=m[:, 3:6].copy(), r=m[:, 6].copy())
