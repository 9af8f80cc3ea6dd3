"""A person seen in one view only: no 3D, but a viewing ray that says the person is still somewhere on it.

Why: one view cannot triangulate, so such a person is published as an OOD ``missing_person`` under its
track id. Without more, the track would expire ``track_expire_s`` after its last 3D sighting, the motion
service would then delete the person's occupancy key, and a shield would decide on the other people alone
while someone the cameras still see stands in the cell. The ray through the person's keypoints (their
median, undistorted) lets the tracker keep the track whose last position could lie on it (tracking.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.pose2d.detector import Detection2D
from services.pose2d.triangulation import undistort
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


def viewing_ray(cam: CameraModel, det: Detection2D, min_confidence: float) -> ViewRay | None:
    """The ray through the median of the detection's confident keypoints, or None with fewer than
    :data:`MIN_RAY_JOINTS` of them (too little to say where the person is)."""
    ok = det.confidence >= min_confidence
    if ok.sum() < MIN_RAY_JOINTS:
        return None
    uv = np.median(undistort(det.keypoints[ok], cam.K, cam.dist), axis=0)
    d = cam.R.T @ np.linalg.solve(cam.K, np.array([uv[0], uv[1], 1.0]))
    return ViewRay(cam.cam, -cam.R.T @ cam.t, d / np.linalg.norm(d))
