"""Procedural human: 13 joints from a few body-state parameters by forward kinematics.

Every limb is a rigid segment of fixed length (bones never stretch), so the simulator's ground truth
is a physically consistent skeleton. Segment lengths are fractions of stature H after Winter,
"Biomechanics and Motor Control of Human Movement" (4th ed., Fig. 4.1): thigh 0.245 H, shank
0.246 H, upper arm 0.186 H, forearm 0.146 H, ankle height 0.039 H; joint-centre widths (hips
~0.11 H, shoulders ~0.21 H) are narrower than the bony breadths of that figure.
"""
from __future__ import annotations

import math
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


ARM_ABDUCTION = 0.12  # rad: arms hang slightly away from the trunk
REACH_MAX = 0.93  # scripted wrist targets stay within this fraction of the arm's length


def two_link_elbow(shoulder: np.ndarray, wrist: np.ndarray, l1: float, l2: float,
                   pole: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and (reachable) wrist for a wrist target: law of cosines, bend towards ``pole``.

    A target out of reach is pulled along the shoulder-target line to 0.999 of the arm's length
    (bone lengths stay exact); scripts keep their targets within :data:`REACH_MAX` of it, because
    near full stretch (an IK singularity) the elbow whips round far faster than the wrist."""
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

    The pelvis height keeps the lower foot at ankle height (no floating, no sinking). Scalar math
    in the body frame (x forward, y left, z up), then one rotation: this runs for every governor
    cell and every tick, and small-array numpy calls would cost several times more."""
    th, sk = dims.thigh, dims.shank
    legs_z = [th * math.cos(st.hip[i]) + sk * math.cos(st.hip[i] - st.knee[i]) for i in (0, 1)]
    pz = dims.ankle_height + max(legs_z)
    ux, uz = math.sin(st.lean), math.cos(st.lean)
    shx, shz = dims.trunk * ux, dims.trunk * uz
    hw, sw = 0.5 * dims.hip_width, 0.5 * dims.shoulder_width
    b = [(0.0, 0.0, 0.0)] * NUM_JOINTS
    b[J["head"]] = (shx + dims.neck_head * ux, 0.0, shz + dims.neck_head * uz)
    ca, sa = math.cos(ARM_ABDUCTION), math.sin(ARM_ABDUCTION)
    for i, (side, sign) in enumerate((("l", 1.0), ("r", -1.0))):
        hy = sign * hw
        b[J[f"{side}_hip"]] = (0.0, hy, 0.0)
        a1, a2 = st.hip[i], st.hip[i] - st.knee[i]
        kx, kz = th * math.sin(a1), -th * math.cos(a1)
        b[J[f"{side}_knee"]] = (kx, hy, kz)
        b[J[f"{side}_ankle"]] = (kx + sk * math.sin(a2), hy, kz - sk * math.cos(a2))
        sy = sign * sw
        b[J[f"{side}_shoulder"]] = (shx, sy, shz)
        # Sagittal direction (sin a, 0, -cos a) tilted outwards by the abduction about body x.
        s1, s2 = st.shoulder[i], st.shoulder[i] + st.elbow[i]
        u1 = (math.sin(s1), sign * sa * math.cos(s1), -ca * math.cos(s1))
        u2 = (math.sin(s2), sign * sa * math.cos(s2), -ca * math.cos(s2))
        lu, lf = dims.upper_arm, dims.forearm
        e = (shx + lu * u1[0], sy + lu * u1[1], shz + lu * u1[2])
        b[J[f"{side}_elbow"]] = e
        b[J[f"{side}_wrist"]] = (e[0] + lf * u2[0], e[1] + lf * u2[1], e[2] + lf * u2[2])
    c, s_ = math.cos(st.yaw), math.sin(st.yaw)
    body = np.array(b)
    out = np.empty((NUM_JOINTS, 3))
    out[:, 0] = c * body[:, 0] - s_ * body[:, 1] + st.xy[0]
    out[:, 1] = s_ * body[:, 0] + c * body[:, 1] + st.xy[1]
    out[:, 2] = body[:, 2] + pz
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
