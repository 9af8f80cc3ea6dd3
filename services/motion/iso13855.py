"""ISO 13855 occupancy: every joint inside a ball growing at v_max from the last valid measurement.

Set of joint j at time tau after the anchor's capture: B(P_j, r_meas_j + v_max tau), with
r_meas_j = max(r_min, sqrt(chi2_3(level) lambda_max(C_j))) the radius of the sphere that contains the
level-ellipsoid of the measurement covariance (for a Gaussian error the truth lies inside with
probability >= level). The radius formula itself is shared.reachability.iso13855_radii.

Anchoring is what keeps the sets sound when Algorithm 1 feeds predicted poses back into H: centres
stay at the last *measured* (valid) pose and tau is counted from that pose's capture stamp, so an OOD
tick or a silent camera makes the sets grow, never shrink or freeze; once the anchor is older than
``max_anchor_age_s`` the sets are marked invalid (the consumer falls back to its own worst case).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from shared.reachability import iso13855_radii


@dataclass(frozen=True)
class Anchor:
    """The last valid measured pose: centres [J, 3], measurement radii [J] (m), capture stamp (s)."""

    pose: np.ndarray
    r_meas: np.ndarray
    stamp: float


@dataclass(frozen=True)
class SphereSets:
    """Per step s = 0..K and joint j: ball (centers[s, j], radii[s, j]) at ``stamp + t_offsets[s]``."""

    t_offsets: np.ndarray  # [S]
    centers: np.ndarray  # [S, J, 3]
    radii: np.ndarray  # [S, J]
    valid: np.ndarray  # [S] bool


def measurement_radius(covs: np.ndarray, chi2_level: float, r_min: float = 0.0) -> np.ndarray:
    """[J, 3, 3] covariances -> [J] radii sqrt(chi2_3(level) lambda_max), floored at r_min."""
    return _radius(covs, float(chi2.ppf(chi2_level, df=3)), r_min)


def _radius(covs: np.ndarray, q: float, r_min: float) -> np.ndarray:
    lam = np.linalg.eigvalsh(np.asarray(covs, dtype=np.float64))[..., -1]
    return np.maximum(np.sqrt(q * np.maximum(lam, 0.0)), r_min)


class Iso13855Sets:
    """Builds the K_P + 1 ISO 13855 steps (step 0 = now) from an :class:`Anchor`."""

    def __init__(self, v_max: float, k_pred: int, dt: float, *, chi2_level: float = 0.99,
                 r_min: float = 0.005, max_anchor_age_s: float = 1.0) -> None:
        if v_max <= 0 or dt <= 0 or k_pred < 1 or max_anchor_age_s <= 0:
            raise ValueError("need v_max > 0, dt > 0, k_pred >= 1, max_anchor_age_s > 0")
        self.v_max = v_max
        self.t_offsets = np.arange(k_pred + 1, dtype=np.float64) * dt
        self._q = float(chi2.ppf(chi2_level, df=3))
        self.chi2_level = chi2_level
        self.r_min = r_min
        self.max_anchor_age_s = max_anchor_age_s

    def anchor(self, pose: np.ndarray, covs: np.ndarray, stamp: float) -> Anchor:
        return Anchor(np.array(pose, dtype=np.float64), _radius(covs, self._q, self.r_min), float(stamp))

    def sets(self, stamp: float, anchor: Anchor | None, num_joints: int) -> SphereSets:
        """Sets for the tick at capture time ``stamp``; all invalid without a recent anchor."""
        s = self.t_offsets.shape[0]
        if anchor is None or stamp - anchor.stamp > self.max_anchor_age_s:
            return SphereSets(self.t_offsets, np.zeros((s, num_joints, 3)), np.zeros((s, num_joints)),
                              np.zeros(s, dtype=bool))
        age = max(stamp - anchor.stamp, 0.0)
        radii = iso13855_radii(age + self.t_offsets, anchor.r_meas, self.v_max)
        centers = np.broadcast_to(anchor.pose, (s,) + anchor.pose.shape).copy()
        return SphereSets(self.t_offsets, centers, radii, np.ones(s, dtype=bool))
