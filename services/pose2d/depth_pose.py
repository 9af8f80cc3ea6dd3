"""Depth-camera path (RealSense D435i, notes §3.4): 3D joints from one view's 2D pose and aligned depth.

Per joint: the median of the valid depths in a small window round its (undistorted) pixel, plus a
surface-to-joint-centre offset (the camera sees skin and clothes, the joint lies inside the limb), then
the pinhole back-projection X = z ((u - cx)/fx, (v - cy)/fy, 1). Covariance to first order in (u, v, z):
J = [[z/fx, 0, (u-cx)/fx], [0, z/fy, (v-cy)/fy], [0, 0, 1]], Sigma_X = J diag(Sigma_uv, sigma_z^2) J^T
+ eps^2 I, with the stereo-depth noise sigma_z = c z^2 (RMS error of active stereo grows with z^2;
c = subpixel / (f_depth * baseline), about 0.08 / (385 px * 0.05 m) for the D435) combined with the
surface-offset spread. Moved to the world frame with the colour camera's extrinsics.

OOD (the paper's rule): a joint whose depth differs from the median of the person's joint depths by
more than 0.8 m (an occluder in front, background behind a thin limb) makes the pose OOD; so does a
joint without any valid depth in its window (a hole).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.pose2d.detector import Detection2D
from services.pose2d.triangulation import undistort_with_cov
from shared.messages import CameraModel, Pose3D

OOD_DEPTH_M = 0.8  # paper: |z_joint - median z| above this -> OOD
D435_NOISE_C = 0.08 / (385.0 * 0.05)  # sigma_z = c z^2 (m), subpixel 0.08, f 385 px, baseline 50 mm


@dataclass(frozen=True)
class DepthModel:
    """Depth noise and geometry parameters of the depth path."""

    window: int = 5  # odd, px
    noise_c: float = D435_NOISE_C  # sigma_z = noise_c * z^2
    surface_offset_m: float = 0.05  # mean depth of a joint centre behind the visible surface
    surface_std_m: float = 0.03  # spread of that offset over joints and people
    eps_m: float = 0.01  # isotropic term
    ood_depth_m: float = OOD_DEPTH_M
    min_depth_m: float = 0.1
    max_depth_m: float = 10.0


def window_depth(depth_m: np.ndarray, uv: np.ndarray, window: int, lo: float, hi: float) -> np.ndarray:
    """Median of the valid depths (lo < z < hi; 0 = no data) in a window x window box round each pixel
    [J, 2]; NaN where the box has none or lies outside the image."""
    h, w = depth_m.shape
    r = window // 2
    out = np.full(uv.shape[0], np.nan)
    for j, (u, v) in enumerate(np.rint(uv).astype(int)):
        if not (0 <= u < w and 0 <= v < h):
            continue
        patch = depth_m[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1]
        ok = patch[(patch > lo) & (patch < hi)]
        if ok.size:
            out[j] = float(np.median(ok))
    return out


def deproject_with_cov(uv: np.ndarray, cov_uv: np.ndarray, z: np.ndarray, var_z: np.ndarray, K: np.ndarray,
                       eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points [J, 3] and covariances [J, 3, 3] from undistorted pixels, depth and their variances."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xn, yn = (uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy
    X = np.stack([z * xn, z * yn, z], axis=1)
    n = uv.shape[0]
    J = np.zeros((n, 3, 3))
    J[:, 0, 0], J[:, 0, 2] = z / fx, xn
    J[:, 1, 1], J[:, 1, 2] = z / fy, yn
    J[:, 2, 2] = 1.0
    S = np.zeros((n, 3, 3))
    S[:, :2, :2] = cov_uv
    S[:, 2, 2] = var_z
    C = J @ S @ np.swapaxes(J, -1, -2)
    return X, 0.5 * (C + np.swapaxes(C, -1, -2)) + eps**2 * np.eye(3)


class DepthPoseEstimator:
    """One view's detection + aligned depth (metres, same pixel grid as the colour image) -> Pose3D."""

    def __init__(self, cam: CameraModel, model: DepthModel | None = None) -> None:
        self.cam = cam
        self.m = model or DepthModel()

    def estimate(self, det: Detection2D, depth_m: np.ndarray, seq: int, stamp: float, human: str,
                 source: str) -> Pose3D:
        m = self.m
        if depth_m.ndim != 2 or depth_m.shape != (self.cam.height, self.cam.width):
            raise ValueError(f"depth frame {depth_m.shape} does not match camera {self.cam.cam} "
                             f"({self.cam.height}x{self.cam.width}): align depth to colour first")
        uv, cov = undistort_with_cov(det.keypoints, det.cov, self.cam.K, self.cam.dist)
        zs = window_depth(depth_m, det.keypoints, m.window, m.min_depth_m, m.max_depth_m)
        reasons = []
        if np.isnan(zs).any():
            reasons.append("depth_hole")
        med = float(np.nanmedian(zs)) if np.isfinite(zs).any() else float("nan")
        if not np.isfinite(med):
            return Pose3D(seq=seq, stamp=stamp, human=human, ood=True, ood_reason="depth_hole", source=source)
        if (np.abs(zs - med) > m.ood_depth_m).any():
            reasons.append("depth_outlier")
        z = np.where(np.isfinite(zs), zs, med) + m.surface_offset_m  # holes: placeholder, pose is OOD anyway
        var_z = (m.noise_c * z**2) ** 2 + m.surface_std_m**2
        Xc, Cc = deproject_with_cov(uv, cov, z, var_z, self.cam.K, m.eps_m)
        R, t = self.cam.R, self.cam.t
        Xw = (Xc - t) @ R  # R^T (X - t), row-wise
        Cw = np.swapaxes(R, -1, -2)[None] @ Cc @ R[None]
        if det.ood:
            reasons.append(det.ood_reason or "detector_ood")
        return Pose3D(seq=seq, stamp=stamp, human=human, joints=Xw, covs=0.5 * (Cw + np.swapaxes(Cw, -1, -2)),
                      ood=bool(reasons), ood_reason=",".join(reasons), ood_score=det.ood_score, source=source)
