"""Franka Emika Panda: modified (Craig) DH kinematics, joint limits, one capsule per link.

Numbers from Franka's published robot parameters (docs/notes/shield.md §2.3): DH rows (a_{i-1}, d_i,
alpha_{i-1}), flange d = 0.107 m, Franka-hand TCP 0.103 m beyond the flange, q limits and the
hardware v / a / jerk limits. The shield plans with the reduced limits of notes §3 (v 1 rad/s,
a 0.8x and jerk 0.5x Franka's). Capsule radii follow SARA shield's Panda model (0.085-0.112 m)
plus a secure radius of 0.02 m, added once in :func:`link_capsules`."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DOF = 7
# (a_{i-1} m, d_i m, alpha_{i-1} rad) of joints 1..7 and the flange (theta_8 = 0).
DH = np.array([
    [0.0, 0.333, 0.0],
    [0.0, 0.0, -np.pi / 2],
    [0.0, 0.316, np.pi / 2],
    [0.0825, 0.0, np.pi / 2],
    [-0.0825, 0.384, -np.pi / 2],
    [0.0, 0.0, np.pi / 2],
    [0.088, 0.0, np.pi / 2],
    [0.0, 0.107, 0.0],  # flange
])
TCP_OFFSET = 0.103  # m along the flange z axis (Franka hand)
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
V_HW = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
A_HW = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
J_HW = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])

# Capsule endpoints are points of the chain: 0 base, 1..7 joint frame origins, 8 flange, 9 TCP.
# Frames 2 and 6 share their origins with 1 and 5, so links run between distinct points.
LINKS: tuple[tuple[str, int, int, float], ...] = (
    ("base", 0, 1, 0.112),
    ("upper_arm", 1, 3, 0.09),
    ("elbow", 3, 4, 0.09),
    ("forearm", 4, 5, 0.085),
    ("wrist", 5, 7, 0.085),
    ("flange", 7, 8, 0.085),
    ("hand", 8, 9, 0.11),
)
SECURE_RADIUS = 0.02


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits used for planning and checked by the tests (rad, rad/s, rad/s^2, rad/s^3)."""

    q_min: np.ndarray = field(default_factory=lambda: Q_MIN.copy())
    q_max: np.ndarray = field(default_factory=lambda: Q_MAX.copy())
    v: np.ndarray = field(default_factory=lambda: np.minimum(V_HW, 1.0))
    a: np.ndarray = field(default_factory=lambda: 0.8 * A_HW)
    j: np.ndarray = field(default_factory=lambda: 0.5 * J_HW)


def _chain(q: np.ndarray, rotations: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Origins [N, 10, 3] (and, if asked, rotations [N, 10, 3, 3]) of the chain frames.

    Modified DH per joint, T = RotX(alpha) TransX(a) RotZ(theta) TransZ(d), written on the columns
    x, y, z of the running rotation instead of 4x4 products (the cycle calls this on ~150
    configurations every 10 ms): with m = R RotX(alpha), the origin moves by a m_x + d m_z and the
    new axes are x' = cos(theta) m_x + sin(theta) m_y, y' = -sin(theta) m_x + cos(theta) m_y, z' = m_z."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n = q.shape[0]
    pos = np.empty((n, 10, 3))
    rot = np.empty((n, 10, 3, 3)) if rotations else None
    x, y, z = (np.broadcast_to(e, (n, 3)) for e in np.eye(3))
    p = np.zeros((n, 3))
    pos[:, 0] = p
    if rot is not None:
        rot[:, 0] = np.eye(3)
    for i in range(8):
        a, d, alpha = DH[i]
        if alpha != 0.0:
            ca, sa = math.cos(alpha), math.sin(alpha)
            if abs(ca) < 1e-12:  # the Panda's +-90 deg twists: a pure swap (cos = 6e-17 dropped)
                y, z = sa * z, -sa * y
            else:
                y, z = ca * y + sa * z, ca * z - sa * y
        if a != 0.0:
            p = p + a * x
        if d != 0.0:
            p = p + d * z
        if i < DOF:
            c, s = np.cos(q[:, i, None]), np.sin(q[:, i, None])
            x, y = c * x + s * y, c * y - s * x
        pos[:, i + 1] = p
        if rot is not None:
            rot[:, i + 1] = np.stack([x, y, z], axis=-1)
    pos[:, 9] = p + TCP_OFFSET * z
    if rot is not None:
        rot[:, 9] = rot[:, 8]
    return pos, rot


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Frames of the chain for configurations q [N, 7]: [N, 10, 4, 4] (base, joints 1..7, flange, TCP)."""
    pos, rot = _chain(q, rotations=True)
    out = np.zeros(pos.shape[:2] + (4, 4))
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = rot, pos, 1.0
    return out


def chain_points(q: np.ndarray) -> np.ndarray:
    """Origins of the chain frames [N, 10, 3] (m, robot base frame)."""
    return _chain(q, rotations=False)[0]


LINK_A = np.array([a for _, a, _, _ in LINKS])
LINK_B = np.array([b for _, _, b, _ in LINKS])
LINK_R = np.array([r for _, _, _, r in LINKS]) + SECURE_RADIUS
LINK_NAMES = [n for n, *_ in LINKS]


def link_capsules(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Link capsules at configurations q [N, 7]: a [N, L, 3], b [N, L, 3], r [L] (secure radius included)."""
    p = chain_points(q)
    return p[:, LINK_A], p[:, LINK_B], LINK_R.copy()


# Bound on the Cartesian acceleration of any capsule endpoint (notes §3, cycle step 4):
# |p''| <= sum_j |qdd_j| rho + (sum_j |qd_j|)^2 rho, rho = the largest distance of a chain point from
# a joint axis, bounded by the arm's length from joint 1 to the TCP.
REACH = float(np.abs(DH[:, 0]).sum() + np.abs(DH[:, 1]).sum() + TCP_OFFSET)


def point_acceleration_bound(v_max: np.ndarray, a_max: np.ndarray) -> float:
    """alpha (m/s^2) for joint speeds <= v_max and accelerations <= a_max (rad/s, rad/s^2)."""
    return float(REACH * (np.sum(a_max) + np.sum(v_max) ** 2))
