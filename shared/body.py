"""Body-part capsules around joint spheres, so the whole body is covered, not only joint centres.

SaRA-style: the capsule of a part spans its two joint spheres with radius max(R_a, R_b) plus half the
part's thickness; hands, head and feet extend beyond their keypoint and get a ball of their own.
Thicknesses (diameters, m) are rough anthropometry in the spirit of DIN 33402-2 (shield.md):
upper arm 0.20, forearm 0.132, thigh 0.203, shank 0.132, torso 0.434; hand reach 0.21 beyond the
wrist, head 0.22 around the head keypoint, foot 0.20 around the ankle."""
from __future__ import annotations

import numpy as np

from shared.joints import JOINT_INDEX as J

# name -> (joint a, joint b, extra radius in m added to max(R_a, R_b))
BODY_PARTS: dict[str, tuple[int, int, float]] = {
    "head": (J["head"], J["head"], 0.22 / 2 + 0.0),
    "neck_l": (J["head"], J["l_shoulder"], 0.12 / 2),
    "neck_r": (J["head"], J["r_shoulder"], 0.12 / 2),
    "shoulders": (J["l_shoulder"], J["r_shoulder"], 0.434 / 2),
    "l_torso": (J["l_shoulder"], J["l_hip"], 0.434 / 2),
    "r_torso": (J["r_shoulder"], J["r_hip"], 0.434 / 2),
    "torso_x1": (J["l_shoulder"], J["r_hip"], 0.434 / 2),
    "torso_x2": (J["r_shoulder"], J["l_hip"], 0.434 / 2),
    "hips": (J["l_hip"], J["r_hip"], 0.434 / 2),
    "l_upper_arm": (J["l_shoulder"], J["l_elbow"], 0.20 / 2),
    "r_upper_arm": (J["r_shoulder"], J["r_elbow"], 0.20 / 2),
    "l_forearm": (J["l_elbow"], J["l_wrist"], 0.132 / 2),
    "r_forearm": (J["r_elbow"], J["r_wrist"], 0.132 / 2),
    "l_hand": (J["l_wrist"], J["l_wrist"], 0.21),
    "r_hand": (J["r_wrist"], J["r_wrist"], 0.21),
    "l_thigh": (J["l_hip"], J["l_knee"], 0.203 / 2),
    "r_thigh": (J["r_hip"], J["r_knee"], 0.203 / 2),
    "l_shank": (J["l_knee"], J["l_ankle"], 0.132 / 2),
    "r_shank": (J["r_knee"], J["r_ankle"], 0.132 / 2),
    "l_foot": (J["l_ankle"], J["l_ankle"], 0.20),
    "r_foot": (J["r_ankle"], J["r_ankle"], 0.20),
}
PART_NAMES: list[str] = list(BODY_PARTS)
PART_JOINTS: np.ndarray = np.array([(a, b) for a, b, _ in BODY_PARTS.values()], dtype=np.int64)
PART_EXTRA: np.ndarray = np.array([e for _, _, e in BODY_PARTS.values()], dtype=float)


def part_radii(joint_radii: np.ndarray) -> np.ndarray:
    """[..., J] joint-sphere radii -> [..., P] capsule radii (max of the two spheres + half thickness).

    A capsule over two balls with the larger radius contains both balls and every ball of that
    radius centred on the segment between them."""
    r = np.asarray(joint_radii, dtype=float)
    return np.maximum(r[..., PART_JOINTS[:, 0]], r[..., PART_JOINTS[:, 1]]) + PART_EXTRA


def part_segments(centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[..., J, 3] joint centres -> capsule segment ends ([..., P, 3], [..., P, 3])."""
    c = np.asarray(centers, dtype=float)
    return c[..., PART_JOINTS[:, 0], :], c[..., PART_JOINTS[:, 1], :]
