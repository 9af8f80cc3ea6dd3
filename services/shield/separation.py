"""Set-based separation: minimum clearance between robot capsules and a person's body-part capsules
over a time window, with the occupancy grown at the human speed bound (paper Sec. III-C).

Times ``tau`` are offsets from the occupancy's capture stamp (never from the receive time), so data
age inflates the sets (SaRA's "time since measurement"). The window is split at the occupancy's step
offsets; each piece is covered by :func:`shared.reachability.interval_cover` (latest valid step at the
piece's start, grown to its end), applied to the body-part capsules: growing both joint balls of a
part by g grows the part capsule radius max(R_a, R_b) + thickness/2 by the same g. Past the last step
the last set keeps growing. The clearance to the union of pieces is the minimum over the pieces."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.shield.workspace import RobotCapsules
from shared.base_pose import BasePose
from shared.capsules import pairwise_capsule_clearance
from shared.messages import Occupancy
from shared.reachability import interval_cover


@dataclass(frozen=True)
class HumanSet:
    """Arrays of one Occupancy message, arranged for the check: per step s and part p the capsule
    segment ``seg[s, p] = (a, b)`` [S, P, 2, 3] (m, robot base frame) and radius ``radii[s, p]`` [S, P]."""

    human: str
    stamp: float
    t_offsets: np.ndarray  # [S]
    seg: np.ndarray  # [S, P, 2, 3]
    radii: np.ndarray  # [S, P]
    valid: np.ndarray  # [S]
    parts: list[str]
    v_max: float  # the producer's growth speed

    @classmethod
    def from_occupancy(cls, occ: Occupancy, base: BasePose | None = None) -> "HumanSet":
        """The message's world-frame sets moved into the robot base frame of ``base`` (None: the base is the
        world); radii are unchanged by the rigid motion."""
        pj = occ.part_joints
        centers = occ.centers if base is None else base.to_base(occ.centers)
        seg = np.stack([centers[:, pj[:, 0]], centers[:, pj[:, 1]]], axis=2)
        return cls(occ.human, occ.stamp, occ.t_offsets, seg, occ.part_radii, occ.valid, list(occ.parts), occ.v_max)

    def worst_case(self) -> "HumanSet":
        """Only step 0 (the last valid pose) kept: the set then grows at the speed bound from it,
        the fallback for data that can no longer be trusted as a prediction."""
        valid = np.zeros_like(self.valid)
        valid[0] = self.valid[0]
        return HumanSet(self.human, self.stamp, self.t_offsets, self.seg, self.radii, valid, self.parts, self.v_max)

    @property
    def horizon_s(self) -> float:
        return float(self.t_offsets[-1])


@dataclass(frozen=True)
class Separation:
    """Minimum clearance (m; negative = overlap) and where it occurs."""

    clearance: float
    part: str
    link: int
    tau: float  # start of the piece (s after the capture stamp) that attains the minimum


def window_pieces(tau_a: float, tau_b: float, t_offsets: np.ndarray) -> list[tuple[float, float]]:
    """[tau_a, tau_b] split at the step offsets strictly inside it."""
    if tau_b < tau_a:
        raise ValueError(f"window end {tau_b} before start {tau_a}")
    cuts = [float(t) for t in t_offsets if tau_a < t < tau_b]
    edges = [tau_a, *cuts, tau_b]
    return list(zip(edges[:-1], edges[1:]))


def window_capsules(h: HumanSet, tau_a: float, tau_b: float, v: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Human capsules covering every body position in [tau_a, tau_b]: (a [N, 3], b [N, 3], r [N], piece
    index per row folded into N = pieces x parts). None when some piece has no valid step before it."""
    segs, rads = [], []
    for t0, t1 in window_pieces(tau_a, tau_b, h.t_offsets):
        cover = interval_cover(t0, t1, h.t_offsets, h.seg, h.radii, h.valid, v)
        if cover is None:
            return None
        segs.append(cover[0])
        rads.append(cover[1])
    seg = np.concatenate(segs, axis=0)
    return seg[:, 0], seg[:, 1], np.concatenate(rads)


def min_separation(h: HumanSet, robot: RobotCapsules, tau_a: float, tau_b: float, v: float) -> Separation | None:
    """Minimum clearance between ``robot`` (valid over the whole window) and person ``h`` over
    [tau_a, tau_b] at speed bound ``v``; None when the occupancy cannot cover the window."""
    caps = window_capsules(h, tau_a, tau_b, v)
    if caps is None:
        return None
    a, b, r = caps
    c = pairwise_capsule_clearance(a, b, r, robot.a, robot.b, robot.r)  # [N, L]
    i, l = np.unravel_index(int(np.argmin(c)), c.shape)
    n_parts = len(h.parts)
    pieces = window_pieces(tau_a, tau_b, h.t_offsets)
    return Separation(float(c[i, l]), h.parts[i % n_parts], int(l), pieces[i // n_parts][0])
