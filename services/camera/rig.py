"""Calibrated pinhole cameras (OpenCV conventions) and the simulator's default two-camera rig.

x_cam = R x_world + t; camera axes x right, y down, z forward; pixels by ``cv2.projectPoints``
(distortion included). The simulator's rig is built in its cell frame (the robot base, z up) and placed in the
world with :func:`placed`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from shared.base_pose import BasePose
from shared.messages import Calibration, CameraModel

MIN_DEPTH_M = 0.05  # points closer than this in front of the lens are not "in view"


@dataclass(frozen=True)
class PinholeCamera:
    cam: str
    width: int
    height: int
    K: np.ndarray  # [3, 3]
    dist: np.ndarray  # [4|5|8|12|14]
    R: np.ndarray  # [3, 3] world -> camera
    t: np.ndarray  # [3]

    @property
    def position(self) -> np.ndarray:
        """Optical centre in the world: -R^T t."""
        return -self.R.T @ self.t

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Camera z (m) of world points [N, 3]."""
        return np.asarray(points, float) @ self.R[2] + self.t[2]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels [N, 2] (distorted), depth [N] and in-view mask [N] of world points [N, 3].

        Points behind the camera get finite but meaningless pixels and in_view False."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(pts, rvec, self.t.astype(np.float64), self.K, self.dist)
        uv = uv.reshape(-1, 2)
        z = self.depth(pts)
        ok = np.isfinite(uv).all(axis=1)
        uv = np.where(ok[:, None], uv, -1.0)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= self.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= self.height - 1)
        return uv, z, ok & inside & (z > MIN_DEPTH_M)

    def model(self) -> CameraModel:
        return CameraModel(cam=self.cam, width=self.width, height=self.height, K=self.K, dist=self.dist,
                           R=self.R, t=self.t)

    @classmethod
    def from_model(cls, m: CameraModel) -> "PinholeCamera":
        return cls(m.cam, m.width, m.height, np.array(m.K, float), np.array(m.dist, float),
                   np.array(m.R, float), np.array(m.t, float))


def look_at(cam: str, position: np.ndarray, target: np.ndarray, focal_px: float, width: int, height: int,
            dist: np.ndarray | None = None) -> PinholeCamera:
    """Camera at ``position`` looking at ``target`` with the image's x axis level (world z up)."""
    position = np.asarray(position, float)
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks straight up/down: the look-at frame is undefined")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[focal_px, 0.0, (width - 1) / 2.0], [0.0, focal_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    d = np.zeros(5) if dist is None else np.asarray(dist, float)
    return PinholeCamera(cam, width, height, K, d, R, -R @ position)


# Default cell: cameras look at a point between the robot and the approach path.
LOOK_AT = np.array([1.3, 0.0, 0.9])
MILD_DISTORTION = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])  # k1, k2, p1, p2, k3


def sim_rig(cams: list[str], width: int = 640, height: int = 480, distance_m: float = 3.6,
            height_m: float = 2.4, separation_deg: float = 70.0, focal_px: float = 470.0,
            distortion: bool = False) -> list[PinholeCamera]:
    """Cameras on a circle of ``distance_m`` round :data:`LOOK_AT` on the -y side of the cell,
    ``separation_deg`` apart, centred on azimuth -100 deg: both see the robot and the approach
    path along +x (the scenarios' default)."""
    n = len(cams)
    if n < 1:
        raise ValueError("need at least one camera id")
    out = []
    for i, cam in enumerate(cams):
        az = math.radians(-100.0 + separation_deg * ((i - (n - 1) / 2.0) if n > 1 else 0.0))
        pos = LOOK_AT + np.array([distance_m * math.cos(az), distance_m * math.sin(az), 0.0])
        pos[2] = height_m
        out.append(look_at(cam, pos, LOOK_AT, focal_px, width, height, MILD_DISTORTION if distortion else None))
    return out


def placed(camera: PinholeCamera, base: BasePose) -> PinholeCamera:
    """The camera of a cell whose frame sits at ``base`` in the world: x_cam = R x_cell + t with
    x_cell = R_b^T (x_world - o) gives R' = R R_b^T, t' = t - R' o."""
    if base.is_identity:
        return camera
    r = camera.R @ base.rotation.T
    return PinholeCamera(camera.cam, camera.width, camera.height, camera.K, camera.dist, r, camera.t - r @ base.origin)


def calibration(cameras: list[PinholeCamera], stamp: float | None = None) -> Calibration:
    return Calibration(stamp=time.time() if stamp is None else stamp, cameras=[c.model() for c in cameras])
