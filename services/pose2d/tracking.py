"""Stable human ids across frames: gated Hungarian assignment of triangulated people to tracks.

Each track keeps the centroid (coordinate-wise median of the joints, robust to a few bad joints) and
a smoothed velocity; its predicted centroid at a stamp is the constant-velocity extrapolation. The
cost of (observation, track) is the 3D distance to that prediction, gated by ``gate_m`` plus
``gate_speed_mps`` times the time since the track was last seen (a person can have walked that far
meanwhile). linear_sum_assignment picks the assignment; a track nobody matched stays alive (its id
publishes OOD ``missing_person``) until ``expire_s`` after its last sighting, then it is dropped. A sighting
is a 3D match or a single-view ray (single_view.py) passing within that gate of the track's last centroid:
a person one camera still sees keeps its id (and so its occupancy key) however long it lasts; each ray
keeps at most one track, the nearest. An
observation no track takes starts a new id if it has a 3D centroid, OOD or not: a person seen in both
views is there even when its pose is OOD (low confidence, a suspected left/right swap, SLU_2D), and its id
then publishes that OOD pose, so the motion service's sets for it are invalid and a shield stops for it
instead of never hearing of it. A triangulation that failed its checks has no joints, so no centroid,
and spawns nothing.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from services.pose2d.single_view import ViewRay

INFEASIBLE = 1e6
VELOCITY_SMOOTHING = 0.3  # weight of the newest finite-difference velocity (exponential smoothing)


@dataclass
class PersonTrack:
    """One tracked person: id, centroid (m, world), velocity (m/s), last sighting (capture stamp)."""

    id: str
    centroid: np.ndarray
    velocity: np.ndarray
    last_seen: float  # last 3D match (anchors the prediction and the gate)
    created: float
    hits: int = 1
    last_sighted: float = -np.inf  # last single-view sighting (only delays expiry)

    def predict(self, stamp: float) -> np.ndarray:
        return self.centroid + self.velocity * max(stamp - self.last_seen, 0.0)


@dataclass(frozen=True)
class Observation:
    """A person triangulated this tick: its centroid (None: no usable 3D, so no track either)."""

    centroid: np.ndarray | None


@dataclass
class TrackStep:
    """Result of one tick: track id per observation (None: unassigned, dropped), the ids alive but
    unseen in 3D this tick (``single_view``: those of them a single-view ray sighted), the ids that just
    expired, and the ids started this tick."""

    ids: list[str | None]
    missing: list[str] = field(default_factory=list)
    single_view: list[str] = field(default_factory=list)
    expired: list[str] = field(default_factory=list)
    started: list[str] = field(default_factory=list)


def centroid(joints: np.ndarray) -> np.ndarray | None:
    """Coordinate-wise median of the finite joints [J, 3], or None when there is none."""
    ok = np.isfinite(joints).all(axis=1)
    return np.median(joints[ok], axis=0) if ok.any() else None


class PersonTracker:
    """Assigns observations to tracks (see module docstring); ids are ``prefix`` + a counter."""

    def __init__(self, gate_m: float = 0.5, gate_speed_mps: float = 2.5, expire_s: float = 1.0,
                 max_speed_mps: float = 3.0, prefix: str = "h") -> None:
        self.gate_m = gate_m
        self.gate_speed_mps = gate_speed_mps
        self.expire_s = expire_s
        self.max_speed_mps = max_speed_mps
        self.prefix = prefix
        self.tracks: dict[str, PersonTrack] = {}
        self._next = 0

    def predicted(self, stamp: float) -> np.ndarray:
        """Predicted centroids [T, 3] of the live tracks (order of :attr:`tracks`)."""
        return np.array([t.predict(stamp) for t in self.tracks.values()]).reshape(-1, 3)

    def _new_id(self) -> str:
        tid = f"{self.prefix}{self._next}"
        self._next += 1
        return tid

    def _gate(self, t: PersonTrack, stamp: float) -> float:
        return self.gate_m + self.gate_speed_mps * max(stamp - t.last_seen, 0.0)

    def step(self, stamp: float, obs: list[Observation], rays: Sequence[ViewRay] = ()) -> TrackStep:
        tracks = list(self.tracks.values())
        cost = np.full((len(obs), len(tracks)), INFEASIBLE)
        for i, o in enumerate(obs):
            if o.centroid is None:
                continue
            for k, t in enumerate(tracks):
                d = float(np.linalg.norm(o.centroid - t.predict(stamp)))
                if d <= self._gate(t, stamp):
                    cost[i, k] = d
        ids: list[str | None] = [None] * len(obs)
        seen: set[str] = set()
        if obs and tracks:
            for i, k in zip(*linear_sum_assignment(cost)):
                if cost[i, k] < INFEASIBLE:
                    self._update(tracks[k], obs[i].centroid, stamp)  # type: ignore[arg-type]
                    ids[i] = tracks[k].id
                    seen.add(tracks[k].id)
        out = TrackStep(ids)
        unmatched = [t for t in tracks if t.id not in seen]
        sighted = self._sight(unmatched, rays, stamp)
        for t in unmatched:
            if stamp - max(t.last_seen, t.last_sighted) > self.expire_s:
                del self.tracks[t.id]
                out.expired.append(t.id)
            else:
                out.missing.append(t.id)
                if t.id in sighted:
                    out.single_view.append(t.id)
        for i, o in enumerate(obs):
            if ids[i] is None and o.centroid is not None:
                tid = self._new_id()
                self.tracks[tid] = PersonTrack(tid, np.asarray(o.centroid, float), np.zeros(3), stamp, stamp)
                ids[i] = tid
                out.started.append(tid)
        return out

    def _sight(self, unmatched: list[PersonTrack], rays: Sequence[ViewRay], stamp: float) -> set[str]:
        """Ids of the unmatched tracks a ray passes within the gate of (the nearest one per ray); their
        ``last_sighted`` becomes ``stamp``. The last centroid, not the extrapolation: a person occluded in
        one view has often stopped, and the gate grows with the time since the last 3D match anyway."""
        sighted: set[str] = set()
        for ray in rays:
            best = None
            for t in unmatched:
                d = ray.distance(t.centroid)
                if d <= self._gate(t, stamp) and (best is None or d < best[0]):
                    best = (d, t)
            if best is not None:
                best[1].last_sighted = stamp
                sighted.add(best[1].id)
        return sighted

    def _update(self, t: PersonTrack, c: np.ndarray, stamp: float) -> None:
        dt = stamp - t.last_seen
        if dt > 1e-6:
            v = (c - t.centroid) / dt
            speed = float(np.linalg.norm(v))
            if speed > self.max_speed_mps:  # a jump (noise, partial occlusion): no faster than a person
                v *= self.max_speed_mps / speed
            t.velocity = (1 - VELOCITY_SMOOTHING) * t.velocity + VELOCITY_SMOOTHING * v
        t.centroid = np.asarray(c, float)
        t.last_seen = stamp
        t.hits += 1
