"""Turns sphere sets (ISO 13855 or from the motion buffer M) into the Occupancy wire message.

Two modes, one message:

- ``iso13855``: the ISO sets of :mod:`services.motion.iso13855` as they are (epsilon None).
- ``conformal``: step 0 is the ISO set of the current measurement; step k = 1..K_P is the ball
  B(M[k-1] mean, r[k-1, j]) with r from a :class:`RadiusModel` (the paper's alpha[k, j] *
  sqrt(lambda_max(C[k, j])) from a calibration artefact, services/motion/conformal.py). A step whose
  slot in M is NaN (shifted out) or whose radius is not finite falls back to its ISO set, and the
  message says so (``fallback``), so a consumer always gets a sound set or an invalid flag.

Body-part capsules come from shared.body (radius max of the two joint balls + half the thickness).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from services.motion.iso13855 import SphereSets
from shared.body import PART_JOINTS, PART_NAMES, part_radii
from shared.messages import MAX_EXTENT_M, Occupancy

MAX_SET_RADIUS_M = 0.1 * MAX_EXTENT_M  # a larger ball says nothing; its step falls back to ISO 13855 instead


@runtime_checkable
class RadiusModel(Protocol):
    """Set radii for the predicted steps: covs [K_P, J, 3, 3] -> radii [K_P, J] (m; NaN = no set)."""

    epsilon: float
    calibration_id: str

    def radii(self, covs: np.ndarray) -> np.ndarray: ...


class ArtefactRadii:
    """RadiusModel backed by a conformal calibration artefact (services.motion.conformal)."""

    def __init__(self, path: str, model_path: str | None = None) -> None:
        # Imported here: ISO mode must run without the conformal module.
        from services.motion import conformal

        self._conformal = conformal
        self.artefact = conformal.load_calibration(path, model_path)
        self.epsilon = float(self.artefact.epsilon)
        self.calibration_id = self.artefact.id

    def radii(self, covs: np.ndarray) -> np.ndarray:
        return self._conformal.conformal_radii(covs, self.artefact)


@dataclass(frozen=True)
class BuiltSets:
    sets: SphereSets
    fallback: bool  # some predicted step replaced by its ISO set


def predicted_sets(iso: SphereSets, means: np.ndarray, covs: np.ndarray, model: RadiusModel,
                   m_age: int = 0, *, iso_cap: bool = False, grow_m: float = 0.0) -> BuiltSets:
    """Conformal mode: steps 1..K_P from M where M and its radii are finite, else the ISO step; with
    ``iso_cap`` each joint and step takes the ISO ball instead where that is the smaller one.

    The cap keeps the 1 - eps guarantee only where the speed bound holds, and people break it (H36M S5 walking:
    ankles at 3 m/s against v_max 2 m/s). The service caps by default (its ``iso_cap``) for availability;
    ``make bench-conformal`` measures both (rows ``iso_capped_*``).

    After ``m_age`` shifts, slot k of M is the prediction made m_age ticks ago for horizon index
    k + m_age, so its radius uses that index's calibration (alpha[k + m_age]), not alpha[k]: the set is
    the one that was calibrated for that prediction. ``grow_m`` is added to those radii: v_max times how far
    the slots' times are from the times they are published for (MotionService.slot_slip)."""
    k = means.shape[0]
    if iso.t_offsets.shape[0] != k + 1:
        raise ValueError(f"ISO sets have {iso.t_offsets.shape[0]} steps, M has {k} (+1 for now)")
    if not 0 <= m_age:
        raise ValueError("m_age must be >= 0")
    finite_m = np.isfinite(means).all(axis=(1, 2)) & np.isfinite(covs).all(axis=(1, 2, 3))
    n = min(m_age, k)
    # M re-indexed by the horizon it was predicted for; missing slots get a harmless identity
    # covariance for the call and are masked out afterwards (models need not handle NaN).
    orig = np.broadcast_to(np.eye(3), covs.shape).copy()
    orig[n:] = np.where(finite_m[:k - n, None, None, None], covs[:k - n], np.eye(3))
    with np.errstate(invalid="ignore"):
        r_orig = np.asarray(model.radii(orig), dtype=np.float64)
    r = np.full((k,) + r_orig.shape[1:], np.nan)
    r[:k - n] = r_orig[n:]
    with np.errstate(invalid="ignore"):
        ok = finite_m & np.isfinite(r).all(axis=1) & (r >= 0).all(axis=1) & (r + grow_m <= MAX_SET_RADIUS_M).all(axis=1)
    centers, radii, valid = iso.centers.copy(), iso.radii.copy(), iso.valid.copy()
    centers[1:][ok] = means[ok]
    radii[1:][ok] = r[ok] + grow_m
    valid[1:][ok] = True
    if iso_cap:
        # Cap at the ISO 13855 ball where that is smaller (e.g. a prediction from a window full of held
        # frames has huge covariances): P(miss) <= eps + P(speed bound violated), no longer eps alone.
        cap = ok[:, None] & iso.valid[1:, None] & (iso.radii[1:] < radii[1:])
        centers[1:][cap] = iso.centers[1:][cap]
        radii[1:][cap] = iso.radii[1:][cap]
    return BuiltSets(SphereSets(iso.t_offsets, centers, radii, valid), fallback=bool((~ok).any()))


def occupancy_message(
    human: str, seq: int, stamp: float, sets: SphereSets, *, mode: str, v_max: float, model_id: str,
    epsilon: float | None = None, calibration_id: str = "", fallback: bool = False, ood: bool = False,
    flags: list[str] | None = None,
) -> Occupancy:
    """The wire message; invalid steps carry zero centres/radii and ``valid`` False."""
    valid = np.asarray(sets.valid, dtype=bool)
    centers = np.where(valid[:, None, None], sets.centers, 0.0)
    radii = np.where(valid[:, None], sets.radii, 0.0)
    return Occupancy(
        seq=seq, stamp=stamp, human=human, mode=mode, epsilon=epsilon, calibration_id=calibration_id,
        model_id=model_id, v_max=v_max, t_offsets=sets.t_offsets, centers=centers, radii=radii,
        valid=valid, parts=PART_NAMES, part_joints=PART_JOINTS, part_radii=part_radii(radii),
        fallback=fallback, ood=ood, flags=list(flags or []),
    )
