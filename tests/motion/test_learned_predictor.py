"""Shipped deployment model: loads by default, implements Predictor, beats zero velocity."""
from __future__ import annotations

import numpy as np
import pytest

from services.motion.learned_predictor import DEFAULT_MODEL_PATH, load_predictor
from services.motion.predictor import Predictor

requires_model = pytest.mark.skipif(
    not DEFAULT_MODEL_PATH.is_file(),
    reason=f"{DEFAULT_MODEL_PATH} not shipped yet (see models/README.md to reproduce)",
)


@requires_model
def test_shipped_model_loads_and_predicts() -> None:
    pred = load_predictor()
    assert isinstance(pred, Predictor) and (pred.k_in, pred.k_pred, pred.dt) == (50, 10, 0.04)
    # A person walking at 1 m/s along +y: the prediction keeps moving forward.
    rng = np.random.default_rng(0)
    pose = np.array([[0.0, 0.0, 1.7], [0.2, 0, 1.45], [-0.2, 0, 1.45], [0.25, 0, 1.15], [-0.25, 0, 1.15],
                     [0.25, 0, 0.9], [-0.25, 0, 0.9], [0.1, 0, 0.95], [-0.1, 0, 0.95], [0.1, 0, 0.5],
                     [-0.1, 0, 0.5], [0.1, 0, 0.1], [-0.1, 0, 0.1]])
    t = np.arange(50)[:, None, None] * 0.04
    poses = pose[None] + t * np.array([0.0, 1.0, 0.0]) + 0.001 * rng.normal(size=(50, 13, 3))
    mean, cov = pred.predict(poses, None)
    assert mean.shape == (10, 13, 3) and np.linalg.eigvalsh(cov).min() > 0
    assert mean[-1, :, 1].mean() > poses[-1, :, 1].mean() + 0.1


def test_estimated_inputs_shapes_and_spd() -> None:
    import torch

    from services.motion.training.estimated_inputs import simulate_estimated_inputs

    g = torch.Generator().manual_seed(0)
    poses = torch.randn(4, 50, 13, 3) * 0.3 + torch.tensor([0.0, 0.0, 1.0])
    noisy, covs, valid = simulate_estimated_inputs(poses, g)
    assert noisy.shape == poses.shape and covs.shape == (4, 50, 13, 3, 3) and valid.shape == (4, 50)
    assert torch.linalg.eigvalsh(covs.double()).min() > 0
    err = (noisy - poses).norm(dim=-1)
    assert 0.005 < float(err.median()) < 0.2  # cm-level triangulation noise
