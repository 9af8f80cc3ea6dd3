"""Predictor interface of the motion service (Algorithm 1 line 13: f_mot).

Anything with this shape can be plugged into the motion service: the constant-velocity
baseline in ``constant_velocity.py`` and the learned DCT transformer.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Predictor(Protocol):
    """Maps K_I past poses (+ covariances) to K_P future means and covariances.

    Units: metres, world frame; poses [K_I, J, 3]; covs [K_I, J, 3, 3] or None; valid [K_I] bool or None
    (Algorithm 1's v: False for a frame filled in, not measured; None = all measured);
    returns (means [K_P, J, 3], covs [K_P, J, 3, 3]), both float64, covs SPD.
    """

    name: str
    k_in: int
    k_pred: int
    dt: float

    def predict(
        self, poses: np.ndarray, covs: np.ndarray | None, valid: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]: ...
