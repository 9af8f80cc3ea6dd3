"""Model: shapes, untrained == zero velocity, batch consistency, invariances, robustness."""
from __future__ import annotations

import math

import torch

from services.motion.model_config import MotionModelConfig
from services.motion.model import VELOCITY_GAIN_SCALE, DCTFormer, WorldPredictor


def _inputs(b: int, j: int = 13, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    poses = torch.randn(b, 1, j, 3, generator=g) * 0.3 + 0.02 * torch.randn(b, 50, j, 3, generator=g).cumsum(1)
    covs = 1e-4 * torch.eye(3).expand(b, 50, j, 3, 3).clone()
    return poses, covs, torch.ones(b, 50)


def _trained_like(cfg: MotionModelConfig) -> DCTFormer:
    """Perturb every weight (incl. the zero-initialised output) so tests see a non-trivial map."""
    torch.manual_seed(0)
    model = DCTFormer(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def test_untrained_is_zero_velocity() -> None:
    for j, canon, vres, off in ((13, True, False, 0), (22, False, False, 0), (13, True, True, 2), (22, False, True, 2)):
        model = DCTFormer(MotionModelConfig(num_joints=j, canonicalize=canon, velocity_residual=vres,
                                            readout_offset=off)).eval()
        poses, covs, valid = _inputs(4, j)
        mean, sig = WorldPredictor(model)(poses, covs, valid)
        torch.testing.assert_close(mean, poses[:, -1:].expand_as(mean), atol=2e-6, rtol=0)
        assert sig.shape == (4, 10, j, 3, 3)


def test_shapes_triangular_spd_and_batch_consistency() -> None:
    model = _trained_like(MotionModelConfig())
    wp = WorldPredictor(model)
    poses, covs, valid = _inputs(8)
    with torch.no_grad():
        mean, sig = wp(poses, covs, valid)
        m1, s1 = wp(poses[3:4], covs[3:4], valid[3:4])
        from services.motion.model import covariance_features

        _, chol = model(poses, covariance_features(covs, valid))
    assert mean.shape == (8, 10, 13, 3)
    assert torch.all(torch.triu(chol, 1) == 0) and torch.all(torch.diagonal(chol, dim1=-2, dim2=-1) > 0)
    assert torch.linalg.eigvalsh(sig.double()).min() > 0
    torch.testing.assert_close(m1[0], mean[3], atol=1e-5, rtol=1e-5)
    # float32 BLAS blocks a batch of 8 differently from a batch of 1 (CPU- and load-dependent):
    # up to ~2e-4 relative seen; a batch-mixing bug would be O(1)
    torch.testing.assert_close(s1[0], sig[3], atol=1e-6, rtol=1e-3)


def test_translation_invariance_and_yaw_equivariance() -> None:
    model = _trained_like(MotionModelConfig())
    wp = WorldPredictor(model)
    poses, covs, valid = _inputs(2)
    shift = torch.tensor([3.0, -2.0, 0.5])
    a = math.radians(73.0)
    rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    with torch.no_grad():
        mean, sig = wp(poses, covs, valid)
        mt, st = wp(poses + shift, covs, valid)
        mr, sr = wp(poses @ rz.T, rz @ covs @ rz.T, valid)
    torch.testing.assert_close(mt, mean + shift, atol=1e-4, rtol=0)
    torch.testing.assert_close(st, sig, atol=1e-8, rtol=1e-3)
    torch.testing.assert_close(mr, mean @ rz.T, atol=1e-4, rtol=0)
    rzd = rz.double()
    torch.testing.assert_close(sr, rzd @ sig @ rzd.T, atol=1e-8, rtol=1e-3)


def test_extreme_inputs_are_finite() -> None:
    model = _trained_like(MotionModelConfig())
    wp = WorldPredictor(model)
    poses, covs, valid = _inputs(3)
    cases = [
        (torch.zeros_like(poses), covs),
        (poses + 10.0, covs),
        (poses, torch.zeros_like(covs)),
        (poses, 1.0 * torch.eye(3).expand_as(covs)),  # 1e6 mm²
    ]
    with torch.no_grad():
        for p, c in cases:
            mean, sig = wp(p, c, valid)
            assert torch.isfinite(mean).all() and torch.isfinite(sig).all()


def test_velocity_residual_adds_the_ramp_and_keeps_old_state_dicts() -> None:
    """s g (k+1) (p_-1 - p_-2) on top of the DCT path; off, the state_dict is the pre-existing one."""
    cfg_off, cfg_on = MotionModelConfig(), MotionModelConfig(velocity_residual=True)
    off, on = DCTFormer(cfg_off), DCTFormer(cfg_on)
    assert "velocity_gain" not in off.state_dict() and "velocity_gain" in on.state_dict()
    on.load_state_dict({**off.state_dict(), "velocity_gain": torch.full((10,), 0.5)})  # no velocity_shrink: loads as 0
    poses, covs, valid = _inputs(2)
    m_off = WorldPredictor(off.eval())(poses, covs, valid)[0]
    m_on = WorldPredictor(on.eval())(poses, covs, valid)[0]
    ramp = torch.arange(1, 11).view(1, 10, 1, 1)
    torch.testing.assert_close(m_on - m_off, 0.5 * VELOCITY_GAIN_SCALE * ramp * (poses[:, -1:] - poses[:, -2:-1]), atol=1e-5, rtol=1e-4)


def test_velocity_noise_shrink_damps_the_ramp_on_noisy_inputs_only_when_trained() -> None:
    """theta = 0: factor exactly 1 (earlier files unchanged); theta > 0: smaller for larger input
    covariances, 1 at the nominal GT input."""
    from services.motion.model import covariance_features, velocity_noise_shrink

    b, t, j = 2, 50, 13
    eye = torch.eye(3).expand(b, t, j, 3, 3)
    valid = torch.ones(b, t)
    clean = covariance_features(eye * 0.007 ** 2, valid)
    noisy = covariance_features(eye * 0.03 ** 2, valid)
    zero = torch.zeros(10)
    assert torch.equal(velocity_noise_shrink(noisy, zero, j, 0.007), torch.ones(b, 10, j, 1))
    theta = torch.full((10,), 0.1)  # nu = 1
    f_clean, f_noisy = velocity_noise_shrink(clean, theta, j, 0.007), velocity_noise_shrink(noisy, theta, j, 0.007)
    # The nominal (GT) input is never shrunk; beyond it the factor is 1 / (1 + nu (s - S_REF) / S_REF).
    torch.testing.assert_close(f_clean, torch.ones_like(f_clean), rtol=1e-4, atol=1e-6)
    excess = (2 * 0.03 ** 2 - 2 * 0.007 ** 2) / (2 * 0.007 ** 2)
    torch.testing.assert_close(f_noisy, torch.full_like(f_noisy, 1 / (1 + excess)), rtol=1e-4, atol=1e-6)
    # In the model: the ramp term is scaled by exactly that factor.
    cfg = MotionModelConfig(velocity_residual=True)
    model = _trained_like(cfg)
    poses = torch.randn(b, t, j, 3) * 0.1
    with torch.no_grad():
        model.velocity_gain.zero_()
        model.velocity_shrink.zero_()
        base = model(poses, noisy)[0]
        model.velocity_gain.fill_(0.05)
        ramp_full = model(poses, noisy)[0] - base
        model.velocity_shrink.copy_(theta)
        ramp_shrunk = model(poses, noisy)[0] - base
    torch.testing.assert_close(ramp_shrunk, ramp_full * f_noisy, atol=1e-6, rtol=1e-4)
