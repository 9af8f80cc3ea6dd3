"""Global motion restore for the deployment protocol: world coordinates, metres, z up.

Root channels are per-frame increments in the root's own frame (h36m_protocol.md §6):
T_k = T_{k-1} + t_k · R_{k-1} (row vectors, = R^T t in column form), R_k = exp(r_k) · R_{k-1}.
The initial orientation is not in the data, so each sequence is levelled with one rotation:
the floor normal is the normal of the root trajectory's best-fit plane when the person moves
enough, else the mean spine direction (root to thorax).
"""
from __future__ import annotations

import os

import numpy as np

from shared.h36m.dataset import H36MDataMissingError, downsample, load_raw
from shared.h36m.fk import expmap_to_rotmat, forward_kinematics
from shared.h36m.skeleton import JOINTS_13, NUM_H36M_JOINTS

# Below this in-plane spread (std, mm) of the root trajectory the plane fit is ill-posed
# (sitting, phoning) and the body's up direction is used instead.
_MIN_PLANE_SPREAD_MM = 150.0
# Out-of-plane std above this fraction of the in-plane spread: height changes or drift.
_MAX_PLANE_THICKNESS = 0.1
# Ankle joints sit about 8-10 cm above the sole; we put the 2nd-percentile ankle height there.
_ANKLE_HEIGHT_M = 0.09


def integrate_root(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global root rotations [T,3,3] (row-vector form) and positions [T,3] mm, R_0 = I."""
    frames = np.asarray(frames, dtype=np.float64)
    inc_rot = expmap_to_rotmat(frames[:, 3:6])
    n = frames.shape[0]
    rots = np.empty((n, 3, 3))
    pos = np.empty((n, 3))
    r_prev = np.eye(3)
    t_prev = np.zeros(3)
    for k in range(n):
        t_prev = t_prev + frames[k, 0:3] @ r_prev
        r_prev = inc_rot[k] @ r_prev
        rots[k] = r_prev
        pos[k] = t_prev
    return rots, pos


def _rotation_to_z(normal: np.ndarray) -> np.ndarray:
    """Proper rotation Q (column form) with Q @ normal = +z."""
    n = normal / np.linalg.norm(normal)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)
    s = np.linalg.norm(v)
    c = float(n @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def floor_normal(positions_mm: np.ndarray) -> np.ndarray:
    """Estimated up direction [3] of a 32-joint world sequence [T,32,3] (see module doc).

    Plane fit only when well conditioned (in-plane spread >= 15 cm and out-of-plane std
    < 10 % of it: walking, greeting); otherwise the mean spine direction (root -> thorax),
    which stays near vertical when seated, unlike head minus ankles.
    """
    spine = (positions_mm[:, 12] - positions_mm[:, 0]).mean(0)
    spine /= np.linalg.norm(spine)
    root = positions_mm[:, 0]
    centred = root - root.mean(0)
    _, svals, vt = np.linalg.svd(centred, full_matrices=False)
    spread = svals / np.sqrt(max(len(root), 1))
    if spread[1] < _MIN_PLANE_SPREAD_MM or spread[2] > _MAX_PLANE_THICKNESS * spread[1]:
        return spine
    normal = vt[2]
    return normal if normal @ spine > 0 else -normal


def world_positions(frames: np.ndarray) -> np.ndarray:
    """Levelled world positions [T,32,3] metres, z up, from raw rows [T,99] at any frame rate.

    Origin: x, y at the first frame's root; z = 0 on the floor (lowest ankles ≈ 9 cm high).
    """
    frames = np.asarray(frames, dtype=np.float64)
    rots, pos = integrate_root(frames)
    rot = frames[:, 3:].reshape(-1, NUM_H36M_JOINTS, 3)
    xyz = forward_kinematics(rot, root_rotation=rots, root_position=pos)
    q = _rotation_to_z(floor_normal(xyz))
    xyz = xyz @ q.T / 1000.0
    ankles_z = xyz[:, [3, 8], 2]
    xyz[..., 2] -= np.percentile(ankles_z, 2.0) - _ANKLE_HEIGHT_M
    xyz[..., :2] -= xyz[0, 0, :2]
    return xyz


def load_world_sequence(
    subject: str,
    action: str,
    subaction: int,
    fps: int = 25,
    phase: int = 0,
    data_dir: str | os.PathLike[str] | None = None,
) -> np.ndarray:
    """Replayable H3.6M motion: [T, 13, 3] metres, z up, wire joint order (shared/joints.py).

    ``fps`` 50 or 25 (25 keeps raw frames phase, phase+2, ...). Integration runs at 50 fps.
    """
    if fps not in (25, 50):
        raise ValueError(f"fps must be 25 or 50, got {fps}")
    raw = load_raw(subject, action, subaction, data_dir)
    if raw is None:
        raise H36MDataMissingError(f"{subject}/{action}_{subaction} is not in the data set")
    xyz = world_positions(raw)[:, JOINTS_13]
    return downsample(xyz, phase) if fps == 25 else xyz
