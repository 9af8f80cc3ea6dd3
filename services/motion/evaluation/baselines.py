"""Model-free baselines: zero velocity (repeat last frame) and constant velocity at 25 fps."""
from __future__ import annotations

import numpy as np


def zero_velocity(observed: np.ndarray, k_pred: int) -> np.ndarray:
    """[N, K_I, J, 3] -> [N, k_pred, J, 3]: the last observed pose repeated."""
    return np.repeat(observed[:, -1:], k_pred, axis=1)


def constant_velocity(observed: np.ndarray, k_pred: int) -> np.ndarray:
    """p̂(t) = p(K_I) + t · (p(K_I) - p(K_I - 1)), t = 1..k_pred frames."""
    vel = observed[:, -1:] - observed[:, -2:-1]
    steps = np.arange(1, k_pred + 1, dtype=observed.dtype)[None, :, None, None]
    return observed[:, -1:] + steps * vel
