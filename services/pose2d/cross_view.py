"""Cross-view covariance and sigma scale factors from calibration residuals (notes §3.3).

The paper (following Bryan et al. 2012) estimates the cross-covariance of the two views' 2D errors
from residual correlations over a calibration set. On frames with known 3D joints: residual
r = u_detected - u_true per view and channel, normalised by the detector's reported sigma, z = r / sigma;
the per-channel RMS of z is the sigma scale factor and the 4x4 correlation of (z_u1, z_v1, z_u2, z_v2)
gives R12. At run time C12 = D1 R12 D2 with D_i the scaled sigmas (see triangulation.input_covariance).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# 1.4826 * MAD is a consistent estimate of a Gaussian std; rows beyond CLIP of those robust stds in
# any channel are treated as gross errors (OOD) and left out, as §3.3 says to exclude OOD samples.
MAD_TO_STD = 1.4826
DEFAULT_CLIP = 5.0


@dataclass(frozen=True)
class CrossViewModel:
    """Per-channel sigma scale factors (u1, v1, u2, v2) and the 4x4 residual correlation."""

    scale: np.ndarray  # [4]
    corr: np.ndarray  # [4, 4], PSD, unit diagonal
    n_samples: int

    @classmethod
    def fixed(cls, rho_u: float, rho_v: float) -> "CrossViewModel":
        """No scaling, a given cross-view correlation per channel (u with u, v with v)."""
        c = np.eye(4)
        c[0, 2] = c[2, 0] = rho_u
        c[1, 3] = c[3, 1] = rho_v
        return cls(np.ones(4), _nearest_correlation(c), 0)

    @property
    def r12(self) -> np.ndarray:
        """The cross-view block R12 (rows: view-1 u, v; columns: view-2 u, v)."""
        return self.corr[:2, 2:]

    def scale_covariances(self, cov1: np.ndarray, cov2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reported covariances [J, 2, 2] scaled by the calibrated factors: D_s Sigma D_s."""
        d1, d2 = np.diag(self.scale[:2]), np.diag(self.scale[2:])
        return d1 @ cov1 @ d1, d2 @ cov2 @ d2


def normalised_residuals(uv_det: np.ndarray, uv_true: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """z = (u_det - u_true) / sigma per channel, [..., 2]; sigma = sqrt of the reported variances."""
    sig = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
    return (np.asarray(uv_det) - np.asarray(uv_true)) / sig


def _nearest_correlation(c: np.ndarray) -> np.ndarray:
    """Project a symmetric matrix onto the PSD cone (eigenvalue clipping) and renormalise to unit diagonal."""
    c = 0.5 * (c + c.T)
    lam, v = np.linalg.eigh(c)
    c = (v * np.clip(lam, 1e-9, None)) @ v.T
    d = np.sqrt(np.diag(c))
    return c / np.outer(d, d)


def nearest_correlation(c: np.ndarray) -> np.ndarray:
    """Public name of the PSD projection + unit-diagonal renormalisation (artefact loading uses it)."""
    return _nearest_correlation(c)


def estimate_cross_view(z: np.ndarray, clip: float = DEFAULT_CLIP) -> CrossViewModel:
    """Scale factors and correlation from normalised residuals z [N, 4] = (z_u1, z_v1, z_u2, z_v2).

    Robust in the simple sense §3.3 asks for: a MAD-based first scale, rows with any channel beyond
    ``clip`` robust stds dropped, then RMS (scale factor; residuals are taken as zero-mean, a bias is
    part of the error the scaled sigma must cover) and Pearson correlation of the rest."""
    z = np.asarray(z, np.float64).reshape(-1, 4)
    z = z[np.isfinite(z).all(axis=1)]
    if z.shape[0] < 10:
        raise ValueError(f"need at least 10 residual rows to estimate the cross-view model, got {z.shape[0]}")
    med = np.median(z, axis=0)
    mad = np.maximum(MAD_TO_STD * np.median(np.abs(z - med), axis=0), 1e-12)
    keep = (np.abs(z - med) <= clip * mad).all(axis=1)
    zk = z[keep]
    scale = np.sqrt(np.mean(zk**2, axis=0))
    corr = (zk.T @ zk) / zk.shape[0] / np.outer(scale, scale)  # zero-mean correlation, consistent with RMS
    return CrossViewModel(scale, _nearest_correlation(corr), int(zk.shape[0]))


class CrossViewCalibrator:
    """Collects normalised residual rows until ``n_frames`` frames are in, then estimates the model."""

    def __init__(self, n_frames: int, clip: float = DEFAULT_CLIP) -> None:
        self.n_frames = n_frames
        self.clip = clip
        self._rows: list[np.ndarray] = []
        self.frames = 0

    @property
    def done(self) -> bool:
        return self.frames >= self.n_frames

    def add(self, z1: np.ndarray, z2: np.ndarray) -> CrossViewModel | None:
        """Add one frame's [J, 2] residuals per view; returns the model once enough frames are in."""
        self._rows.append(np.concatenate([z1, z2], axis=1))
        self.frames += 1
        if self.frames == self.n_frames:
            return estimate_cross_view(np.concatenate(self._rows), self.clip)
        return None
