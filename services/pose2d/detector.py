"""The 2D detector interface (notes §3.5): one call per stereo tick, per view a list of people.

Backends: :class:`services.pose2d.simulated_detector.SimulatedDetector` (simulator ground truth,
never pixels) and :class:`services.pose2d.yolo_detector.YoloPoseDetector` (images only, per-joint sigma
from the RLE head), an :class:`ImageDetector`. Pixels are those of the original, distorted image;
undistortion belongs to triangulation.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np

from shared.joints import NUM_JOINTS
from shared.messages import SimTruth


@dataclass(frozen=True)
class Detection2D:
    """One person in one view. Arrays follow shared.joints order (13 joints)."""

    cam: str
    keypoints: np.ndarray  # [13, 2] px, original (distorted) image
    cov: np.ndarray  # [13, 2, 2] px^2, reported covariance of keypoints
    confidence: np.ndarray  # [13] in [0, 1] (visibility / keypoint confidence)
    box: np.ndarray  # [4] px: x0, y0, x1, y1
    score: float  # person score in [0, 1]
    source: str  # 'simulated' | 'yolo' | ...
    ood: bool = False  # the detector itself knows this view is unusable (simulator events)
    ood_reason: str = ""
    ood_score: float | None = None

    def __post_init__(self) -> None:
        if self.keypoints.shape != (NUM_JOINTS, 2) or self.cov.shape != (NUM_JOINTS, 2, 2):
            raise ValueError(f"Detection2D shapes {self.keypoints.shape}/{self.cov.shape}, want (13, 2)/(13, 2, 2)")
        if self.confidence.shape != (NUM_JOINTS,) or self.box.shape != (4,):
            raise ValueError(f"Detection2D confidence/box shapes {self.confidence.shape}/{self.box.shape}")


# No detector resolves a keypoint better than (0.5 px)^2 per axis; a smaller positive variance is raised to it.
MIN_KEYPOINT_VAR_PX2 = 0.25


def vetted(det: Detection2D) -> Detection2D:
    """What a detector reports, as far as pose2d can believe it. A covariance that is non-finite, asymmetric
    or not positive definite (zero, negative: triangulation would floor it at eps_m and publish a
    centimetre-sure joint), or a non-finite OOD score, makes the view OOD (``invalid_cov`` /
    ``invalid_score``: its pose is OOD, never valid); variances below :data:`MIN_KEYPOINT_VAR_PX2` are
    raised to it; a non-finite keypoint confidence counts as 0 (``NaN < min_confidence`` passes no check)."""
    why = []
    c = det.cov
    if not np.isfinite(c).all() or np.abs(c - np.swapaxes(c, -1, -2)).max() > 1e-6 * max(np.abs(c).max(), 1.0):
        why.append("invalid_cov")
    else:
        lam, vec = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
        if lam.min() <= 0.0:
            why.append("invalid_cov")
        elif lam.min() < MIN_KEYPOINT_VAR_PX2:
            c = np.einsum("jab,jb,jcb->jac", vec, np.maximum(lam, MIN_KEYPOINT_VAR_PX2), vec)
    score = det.ood_score
    if score is not None and not np.isfinite(score):
        why.append("invalid_score")
        score = None
    conf = np.where(np.isfinite(det.confidence), det.confidence, 0.0)
    if not why and score is det.ood_score and c is det.cov and np.array_equal(conf, det.confidence):
        return det
    reason = ",".join(r for r in (det.ood_reason if det.ood else "", *why) if r)
    return replace(det, cov=c, confidence=conf, ood_score=score, ood=det.ood or bool(why), ood_reason=reason)


def vetted_views(dets: dict[str, list[Detection2D]]) -> dict[str, list[Detection2D]]:
    return {cam: [vetted(d) for d in ds] for cam, ds in dets.items()}


@dataclass(frozen=True)
class StereoInput:
    """What one tick gives a detector: the capture stamp and seq, the camera ids, and either the
    images (real backends) or the simulator truth (simulated backend only)."""

    stamp: float
    seq: int
    cams: tuple[str, ...]
    images: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> HxWx3 BGR uint8
    truth: SimTruth | None = None  # single-person ticks (kept for the one-person pipeline and tests)
    truths: tuple[SimTruth, ...] = ()  # every simulated person of this tick (several-people scenes)
    blind: dict[str, str] = field(default_factory=dict)  # cam -> why its image cannot show a person (view_health.py)

    @property
    def all_truths(self) -> tuple[SimTruth, ...]:
        """The simulator truth of every person in this tick (``truths``, else ``truth``, else none)."""
        if self.truths:
            return self.truths
        return (self.truth,) if self.truth is not None else ()


@runtime_checkable
class Detector2D(Protocol):
    """Any 2D pose backend: per camera id, the people detected in that view (possibly none)."""

    name: str
    source: str  # tag carried by every pose built from this backend ('simulated', 'yolo', ...)

    def detect(self, tick: StereoInput) -> dict[str, list[Detection2D]]: ...


class ImageDetector:
    """Base for backends that see each image on its own (YOLO): ``detect`` runs ``detect_image`` per view
    and never reads ``tick.truth``, so an image backend cannot see ground truth by construction."""

    name = "image"
    source = "image"

    def detect_image(self, cam: str, image: np.ndarray) -> list[Detection2D]:
        raise NotImplementedError

    def detect(self, tick: StereoInput) -> dict[str, list[Detection2D]]:
        missing = [c for c in tick.cams if c not in tick.images]
        if missing:
            raise ValueError(f"no image for cameras {missing}")
        return {c: self.detect_image(c, tick.images[c]) for c in tick.cams}


def best(dets: list[Detection2D]) -> Detection2D | None:
    """The highest-scoring person of a view (single-person pipeline; several people: association.py)."""
    return max(dets, key=lambda d: d.score) if dets else None
