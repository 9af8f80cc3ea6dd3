"""Forward kinematics of the exp-map H3.6M skeleton (row-vector convention, parents first).

p_j = o_j · G_par(j) + p_par(j), G_j = L_j · G_par(j) (h36m_protocol.md §2.2); column-vector
FK silently gives wrong poses, hence the explicit convention. float64 inside, mm out.
"""
from __future__ import annotations

import numpy as np

from shared.h36m.skeleton import NUM_H36M_JOINTS, OFFSETS_MM, PARENTS


def expmap_to_rotmat(r: np.ndarray) -> np.ndarray:
    """Rodrigues: [..., 3] axis-angle -> [..., 3, 3]; identity at θ = 0."""
    r = np.asarray(r, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    safe = np.where(theta > 0, theta, 1.0)
    k = r / safe
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    skew = np.stack(
        [
            np.stack([zero, -kz, ky], -1),
            np.stack([kz, zero, -kx], -1),
            np.stack([-ky, kx, zero], -1),
        ],
        -2,
    )
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), skew.shape)
    return eye + s * skew + (1.0 - c) * (skew @ skew)


def forward_kinematics(
    rotations: np.ndarray,
    root_rotation: np.ndarray | None = None,
    root_position: np.ndarray | None = None,
) -> np.ndarray:
    """Joint positions [T, 32, 3] mm from per-joint exp-maps [T, 32, 3].

    ``rotations[:, 0]`` is the root's own exp-map (ignored when ``root_rotation`` [T,3,3] is
    given, which the deployment protocol uses for the integrated global orientation).
    ``root_position`` [T, 3] mm is the global root translation (zero when None).
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    n = rotations.shape[0]
    local = expmap_to_rotmat(rotations)
    if root_rotation is not None:
        local[:, 0] = root_rotation
    glob = np.empty_like(local)
    pos = np.zeros((n, NUM_H36M_JOINTS, 3))
    glob[:, 0] = local[:, 0]
    if root_position is not None:
        pos[:, 0] = root_position
    for j in range(1, NUM_H36M_JOINTS):
        par = PARENTS[j]
        pos[:, j] = OFFSETS_MM[j] @ glob[:, par] + pos[:, par]
        glob[:, j] = local[:, j] @ glob[:, par]
    return pos


def literature_positions(frames: np.ndarray) -> np.ndarray:
    """Root-removed 32-joint positions [T, 32, 3] mm from raw rows [T, 99] (triplets 0, 1 zeroed)."""
    frames = np.asarray(frames, dtype=np.float64)
    rot = frames[:, 3:].reshape(-1, NUM_H36M_JOINTS, 3).copy()
    rot[:, 0] = 0.0
    return forward_kinematics(rot)
