"""Training losses (metres unless stated): MPJPE, siMLPe velocity loss, the paper's L1 in mm."""
from __future__ import annotations

import torch

from services.motion.cholesky import gaussian_nll


def mpjpe(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean per-joint Euclidean error over [B, T, J, 3]."""
    return torch.linalg.vector_norm(pred - target, dim=-1).mean()


def velocity_loss(pred: torch.Tensor, target: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """MPJPE of frame-to-frame differences (siMLPe), the first against the last observed pose."""
    p = torch.cat([last, pred], 1)
    t = torch.cat([last, target], 1)
    return mpjpe(p[:, 1:] - p[:, :-1], t[:, 1:] - t[:, :-1])


def l1_mm(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The paper's L_pose = 1/(J K_P) Σ ‖d‖₁, in mm (scale vs NLL: motion_model.md §4)."""
    return 1000.0 * (pred - target).abs().sum(-1).mean()


def nll(target: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian NLL per 3-D point in nats, metres."""
    return gaussian_nll(target, mean, chol).mean()
