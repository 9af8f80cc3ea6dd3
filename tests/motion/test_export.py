"""Export parity: frozen TorchScript == eager wrapper; Predictor protocol of the wrapper."""
from __future__ import annotations

import numpy as np
import torch

from services.motion.learned_predictor import LearnedPredictor, export_torchscript
from services.motion.model import DCTFormer, WorldPredictor
from services.motion.model_config import MotionModelConfig
from services.motion.predictor import Predictor


def _model() -> DCTFormer:
    torch.manual_seed(0)
    model = DCTFormer(MotionModelConfig())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def test_torchscript_parity() -> None:
    model = _model()
    g = torch.Generator().manual_seed(1)
    poses = torch.randn(3, 50, 13, 3, generator=g) * 0.3 + 1.0
    covs = 1e-4 * torch.eye(3).expand(3, 50, 13, 3, 3).clone()
    valid = torch.ones(3, 50)
    with torch.no_grad():
        m_e, s_e = WorldPredictor(model)(poses, covs, valid)
        m_t, s_t = export_torchscript(model)(poses, covs, valid)
    torch.testing.assert_close(m_t, m_e, atol=1e-5, rtol=0)
    torch.testing.assert_close(s_t, s_e, atol=1e-9, rtol=1e-5)


def test_learned_predictor_protocol() -> None:
    pred = LearnedPredictor(_model())
    assert isinstance(pred, Predictor)
    poses = np.random.default_rng(0).normal(size=(50, 13, 3)) * 0.1 + [1.0, 2.0, 1.0]
    mean, cov = pred.predict(poses, None)
    assert mean.shape == (10, 13, 3) and cov.shape == (10, 13, 3, 3)
    assert mean.dtype == np.float64 and cov.dtype == np.float64
    assert np.linalg.eigvalsh(cov).min() > 0
    mean2, _ = pred.predict(poses, np.broadcast_to(1e-4 * np.eye(3), (50, 13, 3, 3)).copy())
    assert np.isfinite(mean2).all()


def test_degenerate_probe_input_is_spd() -> None:
    """The motion service probes with all-zero poses: canonicalisation must fall back to identity."""
    pred = LearnedPredictor(_model())
    mean, cov = pred.predict(np.zeros((50, 13, 3)), np.broadcast_to(np.eye(3) * 1e-4, (50, 13, 3, 3)).copy())
    assert np.isfinite(mean).all() and np.linalg.eigvalsh(cov).min() > 0
