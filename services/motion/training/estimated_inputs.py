"""Stage-(iv) inputs without images: a virtual stereo rig + the project's triangulation.

Per batch one rig (motion_model.md §3 "Inputs with covariance without images"): two pinhole
cameras (f = 1000 px) 3-5 m from the person, 1.5-2.5 m high, 40-90° apart; each window is
placed at the rig's focus with a random yaw. 2-D std log-normal (median 4 px, ×1.5 at
wrists/ankles) with occlusion bursts (×5-20 for 0.2-1 s). The 3-D covariance is the first-order
propagation of the project's LS-DLT triangulation, ``services.pose2d.triangulation``
(Σ = J Σ_c Jᵀ + ε² I, analytic Jacobian at the true projections, no cross-view term); if that
module is absent, the equivalent information form Σ = (Σ_c J_cᵀ C_c⁻¹ J_c)⁻¹ + ε² I of the
projection Jacobians is used. The pose noise is temporally correlated,
e_t = ρ e_{t-1} + √(1-ρ²) L_t z_t, ρ ~ U(0.7, 0.9) per 40 ms; some frames are invalid
(pose held, Σ × 100, validity 0). Coordinates: world, metres, z up.
"""
from __future__ import annotations

import math

import numpy as np
import torch

try:  # offline training may import another service's module (it is not a runtime coupling)
    from services.pose2d import triangulation as _triangulation
except ImportError:  # pragma: no cover - depends on the checkout
    _triangulation = None

FOCAL_PX = 1000.0
PRINCIPAL_PX = (640.0, 360.0)
JACOBIAN_STRIDE = 5
MEDIAN_SIGMA_PX = 4.0
ISO_SIGMA_M = 0.01  # ε: same as services.pose2d.triangulation.DEFAULT_EPS_M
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


def _propagate_dlt(
    local: torch.Tensor, cams: list[torch.Tensor], rots: list[torch.Tensor],
    sig1: torch.Tensor, sig2: torch.Tensor,
) -> torch.Tensor:
    """Σ [B,T,J,3,3] of services.pose2d.triangulation's LS-DLT at the true projections.

    The Jacobian (the costly part, ≈ 10 µs per point) is evaluated every JACOBIAN_STRIDE frames
    and held in between (geometry changes little in 160 ms); Σ_c is per frame.
    """
    assert _triangulation is not None
    k = np.array([[FOCAL_PX, 0.0, PRINCIPAL_PX[0]], [0.0, FOCAL_PX, PRINCIPAL_PX[1]], [0.0, 0.0, 1.0]])
    b, t, j, _ = local.shape
    pts = local[:, ::JACOBIAN_STRIDE].reshape(-1, 3).double().numpy()
    mats, uvs = [], []
    for cam, rot in zip(cams, rots):
        r = rot.double().numpy()
        trans = -r @ cam[0].double().numpy()
        p = _triangulation.projection_matrix(k, r, trans)
        h = pts @ p[:, :3].T + p[:, 3]
        mats.append(p)
        uvs.append(h[:, :2] / h[:, 2:3])
    jac = _triangulation.triangulation_jacobian(mats[0], mats[1], uvs[0], uvs[1], pts)
    jac = jac.reshape(b, -1, j, 3, 4).repeat(JACOBIAN_STRIDE, axis=1)[:, :t].reshape(-1, 3, 4)
    n = jac.shape[0]
    sigma_c = np.zeros((n, 4, 4))
    v1 = (sig1.reshape(-1).double().numpy()) ** 2
    v2 = (sig2.reshape(-1).double().numpy()) ** 2
    sigma_c[:, 0, 0] = sigma_c[:, 1, 1] = v1
    sigma_c[:, 2, 2] = sigma_c[:, 3, 3] = v2
    cov = _triangulation.propagate(jac, sigma_c, ISO_SIGMA_M)
    return torch.from_numpy(cov).reshape(*local.shape, 3)


def simulate_estimated_inputs(
    poses: torch.Tensor, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT observed poses [B,T,J,3] m -> (noisy poses, covariances [B,T,J,3,3] m², valid [B,T])."""
    b, t, j, _ = poses.shape
    dtype = poses.dtype
    centre = poses.mean(dim=(1, 2))
    centre = torch.stack([centre[:, 0], centre[:, 1], torch.full_like(centre[:, 0], 1.0)], -1)
    yaw = 2 * math.pi * torch.rand(b, generator=gen)
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rz = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1),
                      torch.stack([zero, zero, one], -1)], -2)  # world -> rig frame
    local = torch.einsum("bij,btkj->btki", rz, poses - centre[:, None, None])
    sep = math.radians(40 + 50 * float(torch.rand(1, generator=gen)))
    cams, rots = [], []
    for azimuth in (0.0, sep):
        dist = 3.0 + 2.0 * float(torch.rand(1, generator=gen))
        height = 1.5 + float(torch.rand(1, generator=gen))
        cam = torch.tensor([[dist * math.cos(azimuth), dist * math.sin(azimuth), height - 1.0]], dtype=dtype)
        cams.append(cam.expand(b, 3))
        rots.append(_look_at(cam, torch.zeros_like(cam))[0])
    sig1, sig2 = _sigma_px(b, t, j, gen), _sigma_px(b, t, j, gen)
    if _triangulation is not None:
        cov_local = _propagate_dlt(local, cams, rots, sig1, sig2)
    else:
        info = sum(_information(local, cam, rot.expand(b, 3, 3), sg)
                   for cam, rot, sg in zip(cams, rots, (sig1, sig2)))
        eye = torch.eye(3, dtype=dtype)
        cov_local = torch.linalg.inv(info + 1e-9 * eye) + ISO_SIGMA_M**2 * eye
    covs = torch.einsum("bji,btkjl,blm->btkim", rz, cov_local.to(dtype), rz)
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
