"""Bounded Cholesky covariance parametrisation and the multivariate Gaussian NLL.

Russell & Reale (2021) predict a Cholesky factor; we bound it (motion_model.md §3):
σ_i = σ_min + softplus(a_i), u_ij = b·tanh(b_ij), C = rows [u_i0, …, 1]/‖·‖, L = diag(σ)·C,
so the per-axis std is exactly σ_i and |ρ| < 1. This avoids the float32 NLL blow-ups that an
unbounded factor gives for large residuals. The NLL uses 3×3 forward substitution
(elementwise, exportable) instead of a batched triangular solve.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_2PI = math.log(2.0 * math.pi)


def bounded_cholesky(raw: torch.Tensor, sigma_min: float, offdiag_bound: float) -> torch.Tensor:
    """Lower-triangular L [..., 3, 3] from raw [..., 6] = (a0, a1, a2, b10, b20, b21)."""
    sig = sigma_min + F.softplus(raw[..., 0:3])
    u10 = offdiag_bound * torch.tanh(raw[..., 3])
    u20 = offdiag_bound * torch.tanh(raw[..., 4])
    u21 = offdiag_bound * torch.tanh(raw[..., 5])
    one = torch.ones_like(u10)
    zero = torch.zeros_like(u10)
    n1 = torch.sqrt(u10 * u10 + 1.0)
    n2 = torch.sqrt(u20 * u20 + u21 * u21 + 1.0)
    row0 = torch.stack([one, zero, zero], -1)
    row1 = torch.stack([u10 / n1, one / n1, zero], -1)
    row2 = torch.stack([u20 / n2, u21 / n2, one / n2], -1)
    corr = torch.stack([row0, row1, row2], -2)
    return sig.unsqueeze(-1) * corr


def gaussian_nll(target: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Per-point NLL [...] of 3-D targets under N(mean, L Lᵀ); units follow the inputs.

    ½‖L⁻¹r‖² + Σ log l_ii + 1.5 log 2π (the paper's Eq. for L_NLL plus the constant).
    """
    r = target - mean
    l00, l11, l22 = chol[..., 0, 0], chol[..., 1, 1], chol[..., 2, 2]
    z0 = r[..., 0] / l00
    z1 = (r[..., 1] - chol[..., 1, 0] * z0) / l11
    z2 = (r[..., 2] - chol[..., 2, 0] * z0 - chol[..., 2, 1] * z1) / l22
    maha = z0 * z0 + z1 * z1 + z2 * z2
    logdet = torch.log(l00) + torch.log(l11) + torch.log(l22)
    return 0.5 * maha + logdet + 1.5 * LOG_2PI


def mahalanobis_sq(target: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Squared Mahalanobis distance [...] (χ²₃-distributed when calibrated)."""
    r = target - mean
    z0 = r[..., 0] / chol[..., 0, 0]
    z1 = (r[..., 1] - chol[..., 1, 0] * z0) / chol[..., 1, 1]
    z2 = (r[..., 2] - chol[..., 2, 0] * z0 - chol[..., 2, 1] * z1) / chol[..., 2, 2]
    return z0 * z0 + z1 * z1 + z2 * z2


def inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    """x with softplus(x) = y (y > 0); used to initialise σ at the stage-1 RMS error."""
    return y + torch.log(-torch.expm1(-y))
