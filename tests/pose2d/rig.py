"""Test rig: a calibrated stereo pair looking at a standing person (notes §3.2 set-up), built with OpenCV."""
from __future__ import annotations

import time

import cv2
import numpy as np

from shared.messages import Calibration, CameraModel, SimTruth

# Standing person at the origin (x right, y away from the cameras, z up), metres, shared.joints order.
STANDING = np.array([
    [0.0, 0.0, 1.65],
    [0.2, 0.0, 1.45], [-0.2, 0.0, 1.45],
    [0.25, 0.0, 1.15], [-0.25, 0.0, 1.15],
    [0.27, 0.05, 0.9], [-0.27, 0.05, 0.9],
    [0.1, 0.0, 0.95], [-0.1, 0.0, 0.95],
    [0.11, 0.02, 0.5], [-0.11, 0.02, 0.5],
    [0.12, 0.0, 0.08], [-0.12, 0.0, 0.08],
])


def look_at(position: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World->camera R, t (OpenCV: x right, y down, z forward) for a camera at ``position``."""
    f = (target - position) / np.linalg.norm(target - position)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return R, -R @ position


def camera(name: str, position, target=(0.0, 0.0, 1.0), f: float = 600.0,
           dist=(0.0, 0.0, 0.0, 0.0, 0.0), size=(640, 480)) -> CameraModel:
    R, t = look_at(np.asarray(position, float), np.asarray(target, float))
    K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1.0]])
    return CameraModel(cam=name, width=size[0], height=size[1], K=K, dist=np.asarray(dist, float), R=R, t=t)


def rig(dist=(0.0, 0.0, 0.0, 0.0, 0.0), distance: float = 3.0, baseline: float = 1.5, f: float = 600.0) -> Calibration:
    """Two cameras ``distance`` m in front of the person (at -y), ``baseline`` m apart, 1.2 m high."""
    cams = [camera("left", (-baseline / 2, -distance, 1.2), f=f, dist=dist),
            camera("right", (baseline / 2, -distance, 1.2), f=f, dist=dist)]
    return Calibration(stamp=time.time(), cameras=cams)


def project(cam: CameraModel, X: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, cam.t, cam.K, cam.dist)
    return uv.reshape(-1, 2)


def sim_truth(calib: Calibration, joints: np.ndarray, seq: int, stamp: float | None = None, human: str = "h0") -> SimTruth:
    """SimTruth as the simulated scene publishes it (distorted pixels, in-view mask, camera depth)."""
    uv = np.stack([project(c, joints) for c in calib.cameras])
    depth = np.stack([(joints @ c.R.T + c.t)[:, 2] for c in calib.cameras])
    in_view = np.stack([(u[:, 0] >= 0) & (u[:, 0] < c.width) & (u[:, 1] >= 0) & (u[:, 1] < c.height) & (d > 0)
                        for u, c, d in zip(uv, calib.cameras, depth)])
    return SimTruth(seq=seq, stamp=time.time() if stamp is None else stamp, human=human, scenario="test",
                    joints=joints, cams=[c.cam for c in calib.cameras], joints2d=uv, in_view=in_view, depth=depth)
