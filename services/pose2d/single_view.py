"""A person seen in one view only: no 3D, but a viewing ray that says the person is still somewhere on it.

Why: one view cannot triangulate, so such a person is published as an OOD ``missing_person`` under its
track id. Without more, the track would expire ``track_expire_s`` after its last 3D sighting, the motion
service would then delete the person's occupancy key, and a shield would decide on the other people alone
while someone the cameras still see stands in the cell. The ray through the person's keypoints (their
median, undistorted) lets the tracker keep the track whose last position could lie on it (tracking.py).

A ray that explains no track is a person nobody has triangulated yet (seen first by one camera, or
occluded in the other since they came in). If it crosses the guarded zone (:class:`GuardZone`), the
tracker starts a provisional track for it, published as OOD (``single_view``), so the shield stops
until both views see the person; the triangulated person then inherits the provisional id.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.pose2d.detector import Detection2D
from services.pose2d.triangulation import undistort
from shared.config import parse_floats
from shared.messages import CameraModel

MIN_RAY_JOINTS = 4  # confident keypoints needed to place a ray (as association needs to score a pair)


@dataclass(frozen=True)
class ViewRay:
    """Camera centre ``origin`` [3] (m, world) and unit ``direction`` [3] towards the person; ``cam`` names the view."""

    cam: str
    origin: np.ndarray
    direction: np.ndarray

    def distance(self, point: np.ndarray) -> float:
        """Distance (m) of a world point from the half-line (points behind the camera: to its centre)."""
        v = np.asarray(point, float) - self.origin
        along = max(float(v @ self.direction), 0.0)
        return float(np.linalg.norm(v - along * self.direction))

    def distance_to_ray(self, other: ViewRay) -> float:
        """Closest distance (m) between the two half-lines: where two cameras' rays of one person meet."""
        w = self.origin - other.origin
        b = float(self.direction @ other.direction)
        d, e = float(self.direction @ w), float(other.direction @ w)
        den = 1.0 - b * b
        if den > 1e-12:  # the lines' closest points, if both lie in front of their cameras
            t, u = (b * e - d) / den, (e - b * d) / den
            if t >= 0.0 and u >= 0.0:
                return float(np.linalg.norm(w + t * self.direction - u * other.direction))
        return min(other.distance(self.origin), self.distance(other.origin))  # else on a boundary (convex)

    def angle_to(self, other: ViewRay) -> float:
        """Angle (rad) between the two directions."""
        return float(np.arccos(np.clip(self.direction @ other.direction, -1.0, 1.0)))


@dataclass(frozen=True)
class GuardZone:
    """Axis-aligned box (m, world) in which a person seen in one view only stops the robot; ``None``
    bounds (the default zone): everywhere. Sized by the integrator: the robot's reach plus the separation
    distance plus a person's reach round the ray's point (the median keypoint, near the hips)."""

    lo: np.ndarray | None = None  # [3] xmin, ymin, zmin
    hi: np.ndarray | None = None  # [3] xmax, ymax, zmax

    @classmethod
    def parse(cls, spec: str) -> GuardZone:
        """``'xmin ymin zmin xmax ymax zmax'`` (spaces or commas), or '' for everywhere."""
        if not spec.strip():
            return cls()
        v = np.array(parse_floats(spec, 6, "guard zone", "(xmin ymin zmin xmax ymax zmax, m)"))
        if not (v[:3] < v[3:]).all():
            raise ValueError(f"guard zone {spec!r}: each min must be below its max")
        return cls(v[:3], v[3:])

    def crossed_by(self, ray: ViewRay) -> bool:
        """Whether the half-line meets the box (slab test); always True for the unbounded zone."""
        if self.lo is None or self.hi is None:
            return True
        t0, t1 = 0.0, np.inf
        for o, d, lo, hi in zip(ray.origin, ray.direction, self.lo, self.hi):
            if abs(d) < 1e-12:
                if not lo <= o <= hi:
                    return False
                continue
            a, b = sorted(((lo - o) / d, (hi - o) / d))
            t0, t1 = max(t0, a), min(t1, b)
            if t0 > t1:
                return False
        return True


def viewing_ray(cam: CameraModel, det: Detection2D, min_confidence: float) -> ViewRay | None:
    """The ray through the median of the detection's confident keypoints, or None with fewer than
    :data:`MIN_RAY_JOINTS` of them (too little to say where the person is)."""
    ok = det.confidence >= min_confidence
    if ok.sum() < MIN_RAY_JOINTS:
        return None
    uv = np.median(undistort(det.keypoints[ok], cam.K, cam.dist), axis=0)
    d = cam.R.T @ np.linalg.solve(cam.K, np.array([uv[0], uv[1], 1.0]))
    return ViewRay(cam.cam, -cam.R.T @ cam.t, d / np.linalg.norm(d))
