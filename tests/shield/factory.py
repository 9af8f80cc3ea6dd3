"""Occupancy messages for the shield tests, built from shared/ (ISO 13855 radii, body-part capsules)."""
from __future__ import annotations

import time

import numpy as np

from services.shield.inputs import StreamState
from shared import keys
from shared.body import PART_JOINTS, PART_NAMES, part_radii
from shared.inbox import Received
from shared.joints import JOINT_INDEX, NUM_JOINTS
from shared.messages import Occupancy
from shared.reachability import iso13855_radii

STEPS = 10
DT = 0.04
T_OFFSETS = np.arange(STEPS + 1) * DT

# A standing person (m) facing the robot, origin between the feet on the floor.
_STANDING = {
    "head": (0.0, 0.0, 1.65), "l_shoulder": (0.0, 0.2, 1.45), "r_shoulder": (0.0, -0.2, 1.45),
    "l_elbow": (0.0, 0.25, 1.15), "r_elbow": (0.0, -0.25, 1.15), "l_wrist": (0.0, 0.27, 0.9),
    "r_wrist": (0.0, -0.27, 0.9), "l_hip": (0.0, 0.1, 0.95), "r_hip": (0.0, -0.1, 0.95),
    "l_knee": (0.0, 0.1, 0.5), "r_knee": (0.0, -0.1, 0.5), "l_ankle": (0.0, 0.1, 0.08),
    "r_ankle": (0.0, -0.1, 0.08),
}
STANDING = np.array([_STANDING[n] for n in sorted(JOINT_INDEX, key=JOINT_INDEX.get)])


def person_occupancy(x: float, y: float = 0.0, *, stamp: float | None = None, seq: int = 0, human: str = "h0",
                     v_max: float = 2.0, r_meas: float = 0.05, ood: bool = False, fallback: bool = False,
                     valid: np.ndarray | None = None) -> Occupancy:
    """ISO 13855 occupancy of a person standing still at (x, y): centres constant, radii grow at v_max."""
    centers = np.broadcast_to(STANDING + np.array([x, y, 0.0]), (STEPS + 1, NUM_JOINTS, 3)).copy()
    radii = iso13855_radii(T_OFFSETS, np.full(NUM_JOINTS, r_meas), v_max)
    return Occupancy(
        seq=seq, stamp=time.time() if stamp is None else stamp, human=human, mode="iso13855", model_id="test",
        v_max=v_max, t_offsets=T_OFFSETS, centers=centers, radii=radii,
        valid=np.ones(STEPS + 1, bool) if valid is None else valid, parts=PART_NAMES, part_joints=PART_JOINTS,
        part_radii=part_radii(radii), fallback=fallback, ood=ood)


def pole_occupancy(x: float, r0: float, *, stamp: float, v_max: float, valid: np.ndarray | None = None) -> Occupancy:
    """One vertical capsule ('pole', joints 0-1) at (x, 0) from z 0 to 2 m, radius r0 + v_max t: the
    clearance to a vertical robot capsule has the closed form x - r_robot - (r0 + v_max tau)."""
    centers = np.zeros((STEPS + 1, NUM_JOINTS, 3))
    centers[:, :, 0] = x
    centers[:, 1, 2] = 2.0
    radii = iso13855_radii(T_OFFSETS, np.full(NUM_JOINTS, r0), v_max)
    # every other joint sits at the pole's foot, in a ball of its own inside the pole (the wire wants every
    # joint covered by a part), so the pole alone sets the clearance
    parts = ["pole"] + [f"foot_{j}" for j in range(2, NUM_JOINTS)]
    joints = np.array([[0, 1]] + [[j, j] for j in range(2, NUM_JOINTS)])
    return Occupancy(
        seq=0, stamp=stamp, human="pole", mode="iso13855", model_id="test", v_max=v_max, t_offsets=T_OFFSETS,
        centers=centers, radii=radii, valid=np.ones(STEPS + 1, bool) if valid is None else valid,
        parts=parts, part_joints=joints, part_radii=radii[:, [0] * len(parts)].copy())


def stream(occ: Occupancy | None, *, t_rx_mono: float, reject_mono: float | None = None, human: str = "h0") -> StreamState:
    key = keys.occupancy(occ.human if occ is not None else human)
    rec = None if occ is None else Received(key, occ, occ.stamp, t_rx_mono)
    return StreamState(key, occ.human if occ is not None else human, rec, reject_mono)
