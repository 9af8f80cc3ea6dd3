"""The uncertainty calibration artefact: per-joint sigma scale factors and cross-view correlation.

Estimated (cross_view.estimate_cross_view, notes §3.3) from a calibration set of detections with known
3D truth, saved as JSON, loaded by the service and used by triangulation in place of the detector's raw
sigma: Sigma_i' = D_i Sigma_i D_i per view and joint, C12 = S1' R12 S2'. Per joint type because the
gap between a detector's sigma and its real error differs by joint (a nose is sharp but sits off the
head centre; hips are vague). :func:`coverage` measures what it buys on held-out data: the fraction of
2D residuals inside the chi-square(2) and of 3D errors inside the chi-square(3) ellipsoid at ``level``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy import stats

from services.pose2d.cross_view import estimate_cross_view, nearest_correlation, normalised_residuals
from services.pose2d.detector import Detection2D
from services.pose2d.triangulation import projection_matrix, triangulate, undistort_with_cov
from shared.joints import JOINT_NAMES, NUM_JOINTS
from shared.messages import CameraModel

KIND = "hrc.pose2d.uncertainty"
VERSION = 1


class UncertaintyFile(BaseModel):
    """The artefact on disk (validated at load; anything off is a clear error, never a silent default)."""

    model_config = ConfigDict(extra="allow")
    kind: str
    version: int
    detector_source: str = Field(min_length=1)
    description: str = ""
    joints: list[str]
    scale: list[list[float]]  # [J][4] (u1, v1, u2, v2)
    corr: list[list[list[float]]]  # [J][4][4]
    n_samples: list[int]
    created: str = ""

    @field_validator("kind")
    @classmethod
    def _kind(cls, v: str) -> str:
        if v != KIND:
            raise ValueError(f"kind {v!r} is not {KIND!r}")
        return v


@dataclass(frozen=True)
class UncertaintyModel:
    """Per-joint scale [J, 4] and correlation [J, 4, 4]; duck-types cross_view.CrossViewModel for the
    stereo estimator (``scale_covariances``, ``r12``)."""

    scale: np.ndarray
    corr: np.ndarray
    n_samples: np.ndarray
    detector_source: str
    description: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scale.shape != (NUM_JOINTS, 4) or self.corr.shape != (NUM_JOINTS, 4, 4):
            raise ValueError(f"uncertainty model shapes {self.scale.shape}/{self.corr.shape}, want (13, 4)/(13, 4, 4)")
        if not (np.isfinite(self.scale).all() and (self.scale > 0).all() and np.isfinite(self.corr).all()):
            raise ValueError("uncertainty model: scale factors must be finite and > 0, correlations finite")
        if np.linalg.eigvalsh(self.corr).min() < -1e-9:
            raise ValueError("uncertainty model: a correlation matrix is not positive semi-definite")

    @property
    def r12(self) -> np.ndarray:
        """Cross-view blocks [J, 2, 2] (rows: view-1 u, v; columns: view-2 u, v)."""
        return self.corr[:, :2, 2:]

    def scale_covariances(self, cov1: np.ndarray, cov2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """D_s Sigma D_s per joint, D_s = diag(scale of that view's u, v)."""
        s1, s2 = self.scale[:, :2], self.scale[:, 2:]
        return (s1[:, :, None] * cov1 * s1[:, None, :], s2[:, :, None] * cov2 * s2[:, None, :])

    def inflated(self, k: float) -> "UncertaintyModel":
        """The same model with every scale factor times ``k`` (correlations unchanged)."""
        return UncertaintyModel(self.scale * k, self.corr, self.n_samples, self.detector_source, self.description,
                                dict(self.extra))

    def summary(self) -> dict[str, list[float]]:
        return {n: np.round(self.scale[j], 2).tolist() for j, n in enumerate(JOINT_NAMES)}

    @classmethod
    def identity(cls, source: str) -> "UncertaintyModel":
        """The raw detector: scale 1, independent views."""
        return cls(np.ones((NUM_JOINTS, 4)), np.tile(np.eye(4), (NUM_JOINTS, 1, 1)), np.zeros(NUM_JOINTS, int), source,
                   "raw detector sigma")


def estimate_uncertainty(z: np.ndarray, source: str, per_joint: bool = True, description: str = "") -> UncertaintyModel:
    """From normalised residuals z [N, J, 4] (NaN rows: not visible / OOD, left out)."""
    z = np.asarray(z, np.float64)
    if z.ndim != 3 or z.shape[1:] != (NUM_JOINTS, 4):
        raise ValueError(f"residuals of shape {z.shape}, want [N, {NUM_JOINTS}, 4]")
    if per_joint:
        models = [estimate_cross_view(z[:, j]) for j in range(NUM_JOINTS)]
    else:
        models = [estimate_cross_view(z.reshape(-1, 4))] * NUM_JOINTS
    return UncertaintyModel(np.stack([m.scale for m in models]), np.stack([m.corr for m in models]),
                            np.array([m.n_samples for m in models]), source, description)


def save_uncertainty(path: str | Path, model: UncertaintyModel, **extra: object) -> None:
    doc = dict(kind=KIND, version=VERSION, detector_source=model.detector_source, description=model.description,
               created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), joints=list(JOINT_NAMES),
               scale=model.scale.tolist(), corr=model.corr.tolist(), n_samples=model.n_samples.tolist(), **extra)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def load_uncertainty(path: str | Path) -> UncertaintyModel:
    """The artefact at ``path``; raises ValueError naming the file and the problem."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"uncertainty artefact {p} does not exist (python -m tools.pose2d_uncertainty makes one)")
    try:
        doc = UncertaintyFile.model_validate_json(p.read_text())
        if doc.version != VERSION or doc.joints != list(JOINT_NAMES):
            raise ValueError(f"version {doc.version} / joints {doc.joints} do not match this code "
                             f"(version {VERSION}, joints {list(JOINT_NAMES)})")
        corr = np.array([nearest_correlation(np.asarray(c, float)) for c in doc.corr])
        extra = {k: v for k, v in (doc.model_extra or {}).items()}
        return UncertaintyModel(np.asarray(doc.scale, float), corr, np.asarray(doc.n_samples, int),
                                doc.detector_source, doc.description, extra)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise ValueError(f"uncertainty artefact {p}: {exc}") from None


# ---------------------------------------------------------------- calibration set and coverage


@dataclass(frozen=True)
class StereoSample:
    """One person in one tick: both views' detections and the truth (3D joints, pixels, visibility)."""

    d1: Detection2D
    d2: Detection2D
    joints: np.ndarray  # [J, 3] m, world
    uv1: np.ndarray  # [J, 2] px, true pixels in view 1
    uv2: np.ndarray
    visible: np.ndarray  # [J] bool, in both views


def residual_rows(samples: list[StereoSample]) -> np.ndarray:
    """z [N, J, 4] of the samples (NaN where a joint is not visible in both views)."""
    rows = np.full((len(samples), NUM_JOINTS, 4), np.nan)
    for i, s in enumerate(samples):
        z = np.concatenate([normalised_residuals(s.d1.keypoints, s.uv1, s.d1.cov),
                            normalised_residuals(s.d2.keypoints, s.uv2, s.d2.cov)], axis=1)
        rows[i, s.visible] = z[s.visible]
    return rows


def triangulation_errors(samples: list[StereoSample], cam1: CameraModel, cam2: CameraModel, model: UncertaintyModel,
                         cross: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """3D errors e [M, 3] of the visible joints and their propagated covariances J Sigma_c J^T [M, 3, 3]
    (without the isotropic term), with the model's scaled sigma (and cross-view block if ``cross``)."""
    P1, P2 = projection_matrix(cam1.K, cam1.R, cam1.t), projection_matrix(cam2.K, cam2.R, cam2.t)
    es, cs = [], []
    for s in samples:
        c1, c2 = model.scale_covariances(s.d1.cov, s.d2.cov)
        u1, c1 = undistort_with_cov(s.d1.keypoints, c1, cam1.K, cam1.dist)
        u2, c2 = undistort_with_cov(s.d2.keypoints, c2, cam2.K, cam2.dist)
        X, C = triangulate(P1, P2, u1, u2, c1, c2, cross=model.r12 if cross else None, eps=0.0)
        es.append((X - s.joints)[s.visible])
        cs.append(C[s.visible])
    return (np.concatenate(es), np.concatenate(cs)) if es else (np.zeros((0, 3)), np.zeros((0, 3, 3)))


def _mahalanobis2(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    return np.einsum("ji,ji->j", e, np.linalg.solve(C, e[..., None])[..., 0])


def fit_inflation(samples: list[StereoSample], cam1: CameraModel, cam2: CameraModel, model: UncertaintyModel,
                  eps: float, level: float = 0.95) -> float:
    """Common factor k on every scale so that the 3D chi-square(3) ``level`` coverage on ``samples`` is
    ``level`` (bisection; coverage grows with k). RMS-matched scales under-cover at 95 % when the
    normalised residuals are heavier-tailed than Gaussian (a bias over a varying sigma is)."""
    e, A = triangulation_errors(samples, cam1, cam2, model, cross=True)
    q3, eye = stats.chi2.ppf(level, 3), np.eye(3)

    def cov_at(k: float) -> float:
        return float(np.mean(_mahalanobis2(e, k * k * A + eps * eps * eye) <= q3))

    lo, hi = 0.25, 8.0
    if cov_at(hi) < level:
        raise ValueError(f"even {hi}x the scale covers only {cov_at(hi):.3f} of the calibration set")
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cov_at(mid) < level else (lo, mid)
    return hi


def coverage(samples: list[StereoSample], cam1: CameraModel, cam2: CameraModel, model: UncertaintyModel,
             cross: bool = True, eps: float = 0.01, level: float = 0.95) -> dict[str, float]:
    """Fraction of visible joints inside the ``level`` chi-square region: 2D per view with the scaled
    covariance, 3D after triangulation with the scaled covariance (and the cross-view block if ``cross``)."""
    q2, q3 = stats.chi2.ppf(level, 2), stats.chi2.ppf(level, 3)
    hits2 = []
    for s in samples:
        c1, c2 = model.scale_covariances(s.d1.cov, s.d2.cov)
        for uv, truth, c in ((s.d1.keypoints, s.uv1, c1), (s.d2.keypoints, s.uv2, c2)):
            hits2.append(_mahalanobis2((uv - truth)[s.visible], c[s.visible]) <= q2)
    e, A = triangulation_errors(samples, cam1, cam2, model, cross)
    hits3 = _mahalanobis2(e, A + eps * eps * np.eye(3)) <= q3
    return {"coverage2d": float(np.mean(np.concatenate(hits2))) if hits2 else float("nan"),
            "coverage3d": float(np.mean(hits3)) if hits3.size else float("nan"), "n_joints": int(hits3.size)}
