"""The simulated cell from the settings: a Franka Panda on its pick-and-place path and its failsafe.

The nominal path uses 0.98 of the joint speed limit (the time scaling may overshoot sdot = 1 by a
rounding error) and the nominal acceleration / jerk bounds of the settings; the time-scaling limits
then follow from the joint limits (services/shield/braking.py)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.shield import panda
from services.shield.braking import ScalingLimits, scaling_limits
from services.shield.config import ShieldSettings
from services.shield.failsafe import Failsafe
from services.shield.trajectory import NominalPath, pick_and_place_path

NOMINAL_SPEED_FRACTION = 0.98


@dataclass(frozen=True)
class Cell:
    limits: panda.JointLimits
    path: NominalPath
    scaling: ScalingLimits
    failsafe: Failsafe


def build_cell(cfg: ShieldSettings, path: NominalPath | None = None) -> Cell:
    lim = panda.JointLimits()
    v_nom = NOMINAL_SPEED_FRACTION * lim.v
    a_nom = np.full(panda.DOF, cfg.nominal_accel)
    j_nom = np.full(panda.DOF, cfg.nominal_jerk)
    path = path or pick_and_place_path(v_nom, a_nom, j_nom)
    sl = scaling_limits(v_nom, a_nom, j_nom, lim.a, lim.j)
    fs = Failsafe(path, sl, cfg.cycle_s, cfg.interval_s, cfg.levels(),
                  panda.point_acceleration_bound(lim.v, lim.a), cfg.verify_margin_m)
    return Cell(lim, path, sl, fs)
