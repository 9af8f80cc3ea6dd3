"""Procedural human: 13 joints from a few body-state parameters by forward kinematics.

Every limb is a rigid segment of fixed length (bones never stretch), so the simulator's ground truth
is a physically consistent skeleton. Segment lengths are fractions of stature H after Winter,
"Biomechanics and Motor Control of Human Movement" (4th ed., Fig. 4.1): thigh 0.245 H, shank
0.246 H, upper arm 0.186 H, forearm 0.146 H, ankle height 0.039 H; joint-centre widths (hips
~0.11 H, shoulders ~0.21 H) are narrower than the bony breadths of that figure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.joints import JOINT_INDEX, NUM_JOINTS

J = JOINT_INDEX


@dataclass(frozen=True)
class BodyDims:
    """Segment lengths (m) of one simulated person of stature ``height``."""

    height: float = 1.75

    @property
    def thigh(self) -> float:
        return 0.245 * self.height

    @property
    def shank(self) -> float:
        return 0.246 * self.height

    @property
    def ankle_height(self) -> float:
        return 0.039 * self.height

    @property
    def hip_width(self) -> float:
        return 0.11 * self.height

    @property
    def shoulder_width(self) -> float:
        return 0.21 * self.height

    @property
    def trunk(self) -> float:
        """Hip centre to shoulder centre (shoulders at ~0.818 H)."""
        return 0.818 * self.height - self.leg_length - self.ankle_height

    @property
    def neck_head(self) -> float:
        """Shoulder centre to head centre (~0.93 H)."""
        return 0.112 * self.height

    @property
    def upper_arm(self) -> float:
        return 0.186 * self.height

    @property
    def forearm(self) -> float:
        return 0.146 * self.height

    @property
    def leg_length(self) -> float:
        return self.thigh + self.shank

    @property
    def arm_length(self) -> float:
        return self.upper_arm + self.forearm


@dataclass(frozen=True)
class BodyState:
    """Everything that fixes a pose: where the person stands and how the limbs are bent.

    Angles in radians. Hip/shoulder flexion positive = limb forward; knee flexion positive = shank
    back; elbow flexion positive = forearm forward. ``reach`` overrides one arm: (side, wrist world
    target, pole direction) solved by two-link inverse kinematics."""

    xy: tuple[float, float]
    yaw: float
    lean: float = 0.0
    hip: tuple[float, float] = (0.0, 0.0)  # (left, right)
    knee: tuple[float, float] = (0.0, 0.0)
    shoulder: tuple[float, float] = (0.0, 0.0)
    elbow: tuple[float, float] = (0.25, 0.25)
    reach: tuple[str, np.ndarray, np.ndarray] | None = None


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sagittal(angle: float) -> np.ndarray:
    """Unit vector hanging down (-z) rotated forward (+x) by ``angle`` about the body's y axis."""
    return np.array([np.sin(angle), 0.0, -np.cos(angle)])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


ARM_ABDUCTION = 0.12  # rad: arms hang slightly away from the trunk


def two_link_elbow(shoulder: np.ndarray, wrist: np.ndarray, l1: float, l2: float,
                   pole: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and (reachable) wrist for a wrist target: law of cosines, bend towards ``pole``.

    A target out of reach is pulled along the shoulder-target line to 0.999 of the arm's length,
    so bone lengths stay exact."""
    d_vec = wrist - shoulder
    d = float(np.linalg.norm(d_vec))
    n = d_vec / d if d > 1e-9 else np.array([0.0, 0.0, -1.0])
    d = float(np.clip(d, abs(l1 - l2) + 1e-3, 0.999 * (l1 + l2)))
    wrist = shoulder + d * n
    a = (l1 * l1 - l2 * l2 + d * d) / (2 * d)
    h = np.sqrt(max(l1 * l1 - a * a, 0.0))
    p = pole - (pole @ n) * n
    if np.linalg.norm(p) < 1e-9:  # pole along the arm: any perpendicular will do
        p = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    p = p / np.linalg.norm(p)
    return shoulder + a * n + h * p, wrist


def pose(dims: BodyDims, st: BodyState) -> np.ndarray:
    """Joints [13, 3] m (wire order) in the world for body state ``st``.

    The pelvis height keeps the lower foot at ankle height (no floating, no sinking)."""
    out = np.empty((NUM_JOINTS, 3))
    rz = rot_z(st.yaw)
    legs_z = [dims.thigh * np.cos(st.hip[i]) + dims.shank * np.cos(st.hip[i] - st.knee[i]) for i in (0, 1)]
    pelvis = np.array([st.xy[0], st.xy[1], dims.ankle_height + max(legs_z)])
    up = np.array([np.sin(st.lean), 0.0, np.cos(st.lean)])
    lat = np.array([0.0, 1.0, 0.0])  # body left
    sh_c = dims.trunk * up
    body = {
        "head": sh_c + dims.neck_head * up,
        "l_shoulder": sh_c + 0.5 * dims.shoulder_width * lat,
        "r_shoulder": sh_c - 0.5 * dims.shoulder_width * lat,
        "l_hip": 0.5 * dims.hip_width * lat,
        "r_hip": -0.5 * dims.hip_width * lat,
    }
    for i, side in enumerate("lr"):
        hip = body[f"{side}_hip"]
        knee = hip + dims.thigh * _sagittal(st.hip[i])
        body[f"{side}_knee"] = knee
        body[f"{side}_ankle"] = knee + dims.shank * _sagittal(st.hip[i] - st.knee[i])
        sign = 1.0 if side == "l" else -1.0
        sh = body[f"{side}_shoulder"]
        abd = _rot_x(sign * ARM_ABDUCTION)  # arm plane tilted outwards
        upper = abd @ _sagittal(st.shoulder[i])
        fore = abd @ _sagittal(st.shoulder[i] + st.elbow[i])
        body[f"{side}_elbow"] = sh + dims.upper_arm * upper
        body[f"{side}_wrist"] = body[f"{side}_elbow"] + dims.forearm * fore
    for name, p in body.items():
        out[J[name]] = pelvis + rz @ p
    if st.reach is not None:
        side, target, pole = st.reach
        sh = out[J[f"{side}_shoulder"]]
        elbow, wrist = two_link_elbow(sh, np.asarray(target, float), dims.upper_arm, dims.forearm, pole)
        out[J[f"{side}_elbow"]] = elbow
        out[J[f"{side}_wrist"]] = wrist
    return out


# Bones of the 13-joint skeleton (for rendering, and the rigid-length checks in tests).
BONES: tuple[tuple[str, str], ...] = (
    ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
    ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
    ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
    ("r_hip", "r_knee"), ("r_knee", "r_ankle"),
    ("l_shoulder", "r_shoulder"), ("l_hip", "r_hip"),
    ("l_shoulder", "l_hip"), ("r_shoulder", "r_hip"),
)
BONE_INDEX: tuple[tuple[int, int], ...] = tuple((J[a], J[b]) for a, b in BONES)
