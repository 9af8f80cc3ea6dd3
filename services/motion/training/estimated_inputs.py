"""Stage-(iv) inputs without images: virtual stereo cameras + first-order covariance propagation.

Used because services/pose2d/triangulation.py did not exist when stage 4 was written
(motion_model.md §3 "Inputs with covariance without images"). Per window:
two pinhole cameras (f = 1000 px) 3-5 m from the person, 1.5-2.5 m high, 40-90° apart;
2-D std log-normal (median 4 px, ×1.5 at wrists/ankles) with occlusion bursts (×5-20 for
0.2-1 s); 3-D covariance of the two-view least-squares triangulation to first order,
Σ = (Σ_c J_cᵀ C_c⁻¹ J_c)⁻¹ + (5 mm)² I (J_c: projection Jacobian, no cross-camera term;
the isotropic term stands for calibration error, as in the paper §III-A); the pose noise is
temporally correlated, e_t = ρ e_{t-1} + √(1-ρ²) L_t z_t with ρ ~ U(0.7, 0.9) per 40 ms;
some frames are invalid (pose held, Σ × 100, validity 0). Coordinates: world, metres, z up.
"""
from __future__ import annotations

import math

import torch

FOCAL_PX = 1000.0
MEDIAN_SIGMA_PX = 4.0
ISO_SIGMA_M = 0.005
# Wrist and ankle indices in the wire order (shared/joints.py): harder to localise in 2-D.
_EXTREMITIES = (5, 6, 11, 12)


def _look_at(cam: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World->camera rotations [B,3,3] (rows: x right, y down, z forward)."""
    fwd = target - cam
    fwd = fwd / fwd.norm(dim=-1, keepdim=True)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=cam.dtype).expand_as(fwd)
    right = torch.linalg.cross(fwd, up)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(fwd, right)
    return torch.stack([right, down, fwd], -2)


def _information(points: torch.Tensor, cam: torch.Tensor, rot: torch.Tensor, sigma_px: torch.Tensor) -> torch.Tensor:
    """Jᵀ C⁻¹ J [B,T,J,3,3] of one camera for points [B,T,J,3], 2-D std [B,T,J] px."""
    xc = torch.einsum("bij,btkj->btki", rot, points - cam[:, None, None])
    z = xc[..., 2].clamp(min=0.3)
    zero = torch.zeros_like(z)
    inv = FOCAL_PX / z
    jac_cam = torch.stack(
        [torch.stack([inv, zero, -inv * xc[..., 0] / z], -1),
         torch.stack([zero, inv, -inv * xc[..., 1] / z], -1)], -2
    )
    jac = jac_cam @ rot[:, None, None]
    return jac.transpose(-1, -2) @ jac / (sigma_px * sigma_px)[..., None, None]


def _sigma_px(b: int, t: int, j: int, gen: torch.Generator) -> torch.Tensor:
    sig = MEDIAN_SIGMA_PX * torch.exp(0.4 * torch.randn(b, 1, j, generator=gen))
    factor = torch.ones(j)
    factor[list(_EXTREMITIES)] = 1.5
    sig = (sig * factor).expand(b, t, j).clone()
    # Occlusion burst: 30 % of windows, 30 % of joints, 5-25 frames (0.2-1 s), ×5-20.
    burst = torch.rand(b, generator=gen) < 0.3
    length = torch.randint(5, 26, (b,), generator=gen)
    start = (torch.rand(b, generator=gen) * (t - length).clamp(min=1)).long()
    frames = torch.arange(t)[None, :]
    in_burst = (frames >= start[:, None]) & (frames < (start + length)[:, None]) & burst[:, None]
    joint_hit = torch.rand(b, 1, j, generator=gen) < 0.3
    mult = 5.0 + 15.0 * torch.rand(b, 1, 1, generator=gen)
    return torch.where(in_burst[..., None] & joint_hit, sig * mult, sig)


def simulate_estimated_inputs(
    poses: torch.Tensor, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT observed poses [B,T,J,3] m -> (noisy poses, covariances [B,T,J,3,3] m², valid [B,T])."""
    b, t, j, _ = poses.shape
    dtype = poses.dtype
    centre = poses[:, :, :, :].mean(dim=(1, 2))
    centre = torch.stack([centre[:, 0], centre[:, 1], torch.full_like(centre[:, 0], 1.0)], -1)
    info = torch.zeros(b, t, j, 3, 3, dtype=dtype)
    az = 2 * math.pi * torch.rand(b, generator=gen)
    sep = torch.deg2rad(40 + 50 * torch.rand(b, generator=gen))
    for azimuth in (az, az + sep):
        dist = 3.0 + 2.0 * torch.rand(b, generator=gen)
        height = 1.5 + torch.rand(b, generator=gen)
        cam = centre + torch.stack(
            [dist * torch.cos(azimuth), dist * torch.sin(azimuth), height - 1.0], -1
        )
        rot = _look_at(cam, centre)
        info = info + _information(poses, cam, rot, _sigma_px(b, t, j, gen))
    eye = torch.eye(3, dtype=dtype)
    covs = torch.linalg.inv(info + 1e-9 * eye) + ISO_SIGMA_M**2 * eye
    covs = 0.5 * (covs + covs.transpose(-1, -2))
    chol = torch.linalg.cholesky(covs)
    rho = 0.7 + 0.2 * torch.rand(b, 1, 1, generator=gen)
    innov = math.sqrt(1.0) * torch.randn(b, t, j, 3, generator=gen)
    noise = torch.empty_like(poses)
    e = (chol[:, 0] @ innov[:, 0].unsqueeze(-1)).squeeze(-1)
    noise[:, 0] = e
    for k in range(1, t):
        step = (chol[:, k] @ innov[:, k].unsqueeze(-1)).squeeze(-1)
        e = rho * e + torch.sqrt(1 - rho * rho) * step
        noise[:, k] = e
    noisy = poses + noise
    # Invalid frames (2-D OOD / detection failure): 20 % of windows, 1-3 frames, not the last.
    valid = torch.ones(b, t, dtype=dtype)
    has_bad = torch.rand(b, generator=gen) < 0.2
    for _ in range(3):
        k = torch.randint(1, t - 1, (b,), generator=gen)
        pick = has_bad & (torch.rand(b, generator=gen) < 0.67)
        idx = torch.nonzero(pick).flatten()
        if idx.numel():
            valid[idx, k[idx]] = 0.0
            noisy[idx, k[idx]] = noisy[idx, k[idx] - 1]
            covs[idx, k[idx]] = covs[idx, k[idx]] * 100.0
    return noisy, covs, valid
