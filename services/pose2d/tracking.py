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

A ray that neither sights an unmatched track nor passes within the gate of a track matched this tick is a
person nobody has triangulated. With a guard zone (single_view.GuardZone) such a ray, if it crosses the zone,
starts a provisional track: no position, only its last ray per camera, published as OOD ``single_view`` so
the shield stops. Later rays keep it: of the same camera within the angle one step can turn a person's ray
(at :data:`NEAREST_DEPTH_M` from the camera), of another camera passing within the gate of its ray (two
views of one person whose pair association failed); it expires like any track. The first 3D observation no
track takes that lies within the gate of one of its rays inherits its id, so the person keeps one occupancy
key; a provisional track a track matched this tick explains the same way is merged into it (dropped: one
person, one id).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from services.pose2d.single_view import GuardZone, ViewRay
from shared.joints import NUM_JOINTS

INFEASIBLE = 1e6
VELOCITY_SMOOTHING = 0.3  # weight of the newest finite-difference velocity (exponential smoothing)
NEAREST_DEPTH_M = 0.5  # nearest a person is taken to stand to a camera: bounds how far one step turns its ray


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
    joints: np.ndarray | None = None  # last reference pose [J, 3] (Observation.joints), and its stamp
    joints_stamp: float = -np.inf

    def predict(self, stamp: float) -> np.ndarray:
        return self.centroid + self.velocity * max(stamp - self.last_seen, 0.0)

    def remember(self, joints: np.ndarray | None, stamp: float) -> None:
        if joints is not None:
            self.joints, self.joints_stamp = np.asarray(joints, float), stamp


@dataclass
class ProvisionalTrack:
    """A person one view sees and nobody has triangulated: no position, the last viewing ray per camera."""

    id: str
    rays: dict[str, ViewRay]
    created: float
    last_sighted: float

    def distance(self, point: np.ndarray) -> float:
        """Distance (m) of a world point from the nearest of its rays."""
        return min(r.distance(point) for r in self.rays.values())


@dataclass(frozen=True)
class Observation:
    """A person triangulated this tick: its centroid (None: no usable 3D, so no track either) and, for a
    valid pose or one OOD only for a left/right swap it undid, its joints (the track's left/right reference)."""

    centroid: np.ndarray | None
    joints: np.ndarray | None = None


@dataclass
class TrackStep:
    """Result of one tick: track id per observation (None: unassigned, dropped), the ids alive but
    unseen in 3D this tick (``single_view``: those of them a single-view ray sighted), the ids that just
    expired, and the ids started this tick; the live provisional ids (``provisional``, of which
    ``provisional_started`` are new), the provisional ids a 3D observation took over (``promoted``), and
    the provisional ids dropped because a matched track explains them (``merged``), and the unexplained
    rays that started nothing because they miss the guard zone (``outside_zone``) or because there is no
    guard (``unguarded``)."""

    ids: list[str | None]
    missing: list[str] = field(default_factory=list)
    single_view: list[str] = field(default_factory=list)
    expired: list[str] = field(default_factory=list)
    started: list[str] = field(default_factory=list)
    provisional: list[str] = field(default_factory=list)
    provisional_started: list[str] = field(default_factory=list)
    promoted: list[str] = field(default_factory=list)
    merged: list[str] = field(default_factory=list)
    outside_zone: int = 0
    unguarded: int = 0


def centroid(joints: np.ndarray) -> np.ndarray | None:
    """Coordinate-wise median of the finite joints [J, 3], or None when there is none."""
    ok = np.isfinite(joints).all(axis=1)
    return np.median(joints[ok], axis=0) if ok.any() else None


class PersonTracker:
    """Assigns observations to tracks (see module docstring); ids are ``prefix`` + a counter. ``guard``
    None: unexplained rays start nothing (no provisional tracks)."""

    def __init__(self, gate_m: float = 0.5, gate_speed_mps: float = 2.5, expire_s: float = 1.0,
                 max_speed_mps: float = 3.0, prefix: str = "h", guard: GuardZone | None = None) -> None:
        self.gate_m = gate_m
        self.gate_speed_mps = gate_speed_mps
        self.expire_s = expire_s
        self.max_speed_mps = max_speed_mps
        self.prefix = prefix
        self.guard = guard
        self.tracks: dict[str, PersonTrack] = {}
        self.provisional: dict[str, ProvisionalTrack] = {}
        self._next = 0

    def live_ids(self) -> list[str]:
        """Every id that publishes this tick: tracks and provisional tracks, sorted."""
        return sorted([*self.tracks, *self.provisional])

    def predicted(self, stamp: float) -> np.ndarray:
        """Predicted centroids [T, 3] of the live tracks (order of :attr:`tracks`)."""
        return np.array([t.predict(stamp) for t in self.tracks.values()]).reshape(-1, 3)

    def references(self, stamp: float, max_age_s: float) -> np.ndarray:
        """Each live track's last valid pose moved with its centroid velocity to ``stamp`` [T, J, 3]; NaN
        for a track without one in the last ``max_age_s`` (limbs go anywhere in longer)."""
        out = np.full((len(self.tracks), NUM_JOINTS, 3), np.nan)
        for k, t in enumerate(self.tracks.values()):
            age = stamp - t.joints_stamp
            if t.joints is not None and 0.0 <= age <= max_age_s:
                out[k] = t.joints + t.velocity * age
        return out

    def _new_id(self) -> str:
        tid = f"{self.prefix}{self._next}"
        self._next += 1
        return tid

    def _gate_since(self, last: float, stamp: float) -> float:
        """The gate (m) grown with the time since ``last``: how far the person may have walked since."""
        return self.gate_m + self.gate_speed_mps * max(stamp - last, 0.0)

    def _gate(self, t: PersonTrack, stamp: float) -> float:
        return self._gate_since(t.last_seen, stamp)

    def _ray_gate(self, p: ProvisionalTrack, stamp: float) -> float:
        return self._gate_since(p.last_sighted, stamp)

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
                    tracks[k].remember(obs[i].joints, stamp)
                    ids[i] = tracks[k].id
                    seen.add(tracks[k].id)
        out = TrackStep(ids)
        self._promote(stamp, obs, out, seen)
        unmatched = [t for t in tracks if t.id not in seen]
        matched = [t for t in self.tracks.values() if t.id in seen]
        sighted, unexplained = self._sight(unmatched, matched, rays, stamp)
        for t in unmatched:
            if stamp - max(t.last_seen, t.last_sighted) > self.expire_s:
                del self.tracks[t.id]
                out.expired.append(t.id)
            else:
                out.missing.append(t.id)
                if t.id in sighted:
                    out.single_view.append(t.id)
        self._merge(matched, out)
        self._provisional_step(stamp, unexplained, out)
        for i, o in enumerate(obs):
            if ids[i] is None and o.centroid is not None:
                tid = self._new_id()
                self.tracks[tid] = PersonTrack(tid, np.asarray(o.centroid, float), np.zeros(3), stamp, stamp)
                self.tracks[tid].remember(o.joints, stamp)
                ids[i] = tid
                out.started.append(tid)
        return out

    def _promote(self, stamp: float, obs: list[Observation], out: TrackStep, seen: set[str]) -> None:
        """3D observations no track took, within the gate of a provisional track's last ray, take its id
        (Hungarian on the ray distance): the person the one view saw is now triangulated."""
        free = [i for i, o in enumerate(obs) if out.ids[i] is None and o.centroid is not None]
        prov = list(self.provisional.values())
        if not free or not prov:
            return
        cost = np.full((len(free), len(prov)), INFEASIBLE)
        for a, i in enumerate(free):
            for b, p in enumerate(prov):
                d = p.distance(obs[i].centroid)  # type: ignore[arg-type]
                if d <= self._ray_gate(p, stamp):
                    cost[a, b] = d
        for a, b in zip(*linear_sum_assignment(cost)):
            if cost[a, b] < INFEASIBLE:
                i, p = free[a], prov[b]
                del self.provisional[p.id]
                self.tracks[p.id] = PersonTrack(p.id, np.asarray(obs[i].centroid, float), np.zeros(3), stamp, p.created)
                self.tracks[p.id].remember(obs[i].joints, stamp)
                out.ids[i] = p.id
                out.promoted.append(p.id)
                seen.add(p.id)

    def _merge(self, matched: list[PersonTrack], out: TrackStep) -> None:
        """Provisional tracks with a ray within ``gate_m`` of a track matched this tick are that person. The
        fixed gate, not one grown with the time since the last sighting: merging ends a stop, so it needs
        the person where the ray last saw them."""
        for p in list(self.provisional.values()):
            if any(p.distance(t.centroid) <= self.gate_m for t in matched):
                del self.provisional[p.id]
                out.merged.append(p.id)

    def _provisional_step(self, stamp: float, rays: list[ViewRay], out: TrackStep) -> None:
        """Unexplained rays keep a provisional track (the same camera's nearest within the angle one step
        can turn a ray, else another camera's nearest whose ray passes within the gate) or, crossing the
        guard zone, start one; provisional tracks unsighted for ``expire_s`` expire."""
        for ray in rays:
            p = self._sighted_provisional(ray, stamp)
            if p is not None:
                p.rays[ray.cam], p.last_sighted = ray, stamp
            elif self.guard is None:
                out.unguarded += 1
            elif self.guard.crossed_by(ray):
                tid = self._new_id()
                self.provisional[tid] = ProvisionalTrack(tid, {ray.cam: ray}, stamp, stamp)
                out.provisional_started.append(tid)
            else:
                out.outside_zone += 1
        for p in list(self.provisional.values()):
            if stamp - p.last_sighted > self.expire_s:
                del self.provisional[p.id]
                out.expired.append(p.id)
            else:
                out.provisional.append(p.id)

    def _sighted_provisional(self, ray: ViewRay, stamp: float) -> ProvisionalTrack | None:
        same: tuple[float, ProvisionalTrack] | None = None
        other: tuple[float, ProvisionalTrack] | None = None
        for p in self.provisional.values():
            gate = self._ray_gate(p, stamp)
            mine = p.rays.get(ray.cam)
            if mine is not None:
                ang = ray.angle_to(mine)
                if ang <= np.arctan2(gate, NEAREST_DEPTH_M) and (same is None or ang < same[0]):
                    same = (ang, p)
            for cam, r in p.rays.items():
                if cam != ray.cam:
                    d = ray.distance_to_ray(r)
                    if d <= gate and (other is None or d < other[0]):
                        other = (d, p)
        best = same or other
        return best[1] if best is not None else None

    def _sight(self, unmatched: list[PersonTrack], matched: list[PersonTrack], rays: Sequence[ViewRay],
               stamp: float) -> tuple[set[str], list[ViewRay]]:
        """Ids of the unmatched tracks a ray passes within the gate of (the nearest one per ray); their
        ``last_sighted`` becomes ``stamp``. The last centroid, not the extrapolation: a person occluded in
        one view has often stopped, and the gate grows with the time since the last 3D match anyway.
        Also the rays that explain nobody: they sight no unmatched track and pass within the gate of no
        track matched this tick (a second detection of a triangulated person is not a new person)."""
        sighted: set[str] = set()
        unexplained: list[ViewRay] = []
        for ray in rays:
            best = None
            for t in unmatched:
                d = ray.distance(t.centroid)
                if d <= self._gate(t, stamp) and (best is None or d < best[0]):
                    best = (d, t)
            if best is not None:
                best[1].last_sighted = stamp
                sighted.add(best[1].id)
            elif not any(ray.distance(t.centroid) <= self._gate(t, stamp) for t in matched):
                unexplained.append(ray)
        return sighted, unexplained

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
