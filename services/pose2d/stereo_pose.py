"""One tick of the pose2d pipeline: two views' detections -> a validated Pose3D (or an OOD one).

Order: pick the person per view, scale the reported covariances by the calibrated factors, undistort
(covariance through the undistortion Jacobian), triangulate with the cross-view block, then check the
result, including that the views agree: a confident joint whose epipolar chi-square (epipolar.py, under
the same covariances) exceeds ``view_disagreement_chi2`` means one view's keypoint is not where the other
view's is, beyond anything its sigma allows, so the triangulation lies between two places
(``views_disagree``). Anything unusable (missing person, a detector-flagged event, low confidence, a failed
triangulation, views that disagree) becomes ``ood=True`` with a reason; a failed triangulation or missing person carries no
joints at all, so no non-finite or absurd value is ever published.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from services.pose2d.config import Pose2DSettings
from services.pose2d.cross_view import CrossViewCalibrator, CrossViewModel, normalised_residuals
from services.pose2d.detector import Detection2D, StereoInput, best
from services.pose2d.epipolar import epipolar_chi2, fundamental_matrix
from services.pose2d.triangulation import (
    input_covariance,
    projection_matrix,
    projective_depths,
    triangulate_with_input_cov,
    undistort_with_cov,
)
from services.pose2d.uncertainty import UncertaintyModel
from shared.codec import validate
from shared.errors import WireError
from shared.messages import Calibration, Pose3D, SimTruth
from shared.metrics import Counters


def _box_size(box: np.ndarray) -> float:
    """sqrt of the box area (px): the person's scale in the image."""
    return float(np.sqrt(max((box[2] - box[0]) * (box[3] - box[1]), 1.0)))


@dataclass(frozen=True)
class TriangulationCheck:
    ok: bool
    reason: str = ""


def check_triangulation(X: np.ndarray, C: np.ndarray, depths: np.ndarray, max_abs_m: float, max_std_m: float) -> TriangulationCheck:
    """Why a triangulated pose cannot be used, if it cannot (reason is the ood_reason suffix)."""
    if not (np.isfinite(X).all() and np.isfinite(C).all()):
        return TriangulationCheck(False, "nonfinite")
    if (depths <= 0).any():
        return TriangulationCheck(False, "behind_camera")
    if (np.abs(X) > max_abs_m).any():
        return TriangulationCheck(False, "out_of_range")
    if np.linalg.eigvalsh(C).max() > max_std_m**2:
        return TriangulationCheck(False, "huge_covariance")
    return TriangulationCheck(True)


class StereoPoseEstimator:
    """Holds the rig (P1, P2, distortion) and the cross-view model; turns detections into Pose3D."""

    def __init__(self, calibration: Calibration, settings: Pose2DSettings, counters: Counters,
                 logger: logging.Logger | None = None) -> None:
        self.s = settings
        self.counters = counters
        self.log = logger or logging.getLogger(__name__)
        names = settings.cams or [c.cam for c in calibration.cameras[:2]]
        if len(names) != 2:
            raise ValueError(f"stereo triangulation needs two cameras; calibration has {[c.cam for c in calibration.cameras]}")
        try:
            self.cam1, self.cam2 = (calibration.camera(n) for n in names)
        except KeyError as exc:
            raise ValueError(f"camera {exc} not in the calibration ({[c.cam for c in calibration.cameras]})") from None
        self.cams = (self.cam1.cam, self.cam2.cam)
        self.P1 = projection_matrix(self.cam1.K, self.cam1.R, self.cam1.t)
        self.P2 = projection_matrix(self.cam2.K, self.cam2.R, self.cam2.t)
        self.F = fundamental_matrix(self.P1, self.P2)
        self.model: CrossViewModel | UncertaintyModel = CrossViewModel.fixed(settings.cross_corr_u, settings.cross_corr_v)
        self.calibrator = CrossViewCalibrator(settings.calibrate_frames) if settings.cross_view == "calibrate" else None
        self.tri_s: list[float] = []  # recent triangulation times (undistort + DLT + propagation)

    # ------------------------------------------------------------------ cross-view calibration
    def _matching_truth(self, d1: Detection2D, d2: Detection2D, truths: tuple[SimTruth, ...]) -> SimTruth | None:
        """The simulated person both views' detections belong to (nearest in both images, within a
        tenth of the box size), or None. Evaluation/calibration only: the detections never name it."""
        i1, i2 = self.cams
        best_t, best_d = None, np.inf
        for t in truths:
            if i1 not in t.cams or i2 not in t.cams:
                continue
            e1 = np.median(np.linalg.norm(d1.keypoints - t.joints2d[t.cams.index(i1)], axis=1))
            e2 = np.median(np.linalg.norm(d2.keypoints - t.joints2d[t.cams.index(i2)], axis=1))
            size = min(_box_size(d1.box), _box_size(d2.box))
            if max(e1, e2) < 0.1 * size and e1 + e2 < best_d:
                best_t, best_d = t, e1 + e2
        return best_t

    def _calibrate(self, tick: StereoInput, d1: Detection2D, d2: Detection2D) -> None:
        """Feed a non-OOD frame with truth into the calibration set; switch models once it is full."""
        if self.calibrator is None or self.calibrator.done or not tick.all_truths or d1.ood or d2.ood:
            return
        t = self._matching_truth(d1, d2, tick.all_truths)
        if t is None:
            return
        z1 = normalised_residuals(d1.keypoints, t.joints2d[t.cams.index(self.cams[0])], d1.cov)
        z2 = normalised_residuals(d2.keypoints, t.joints2d[t.cams.index(self.cams[1])], d2.cov)
        ok = t.in_view[t.cams.index(self.cams[0])] & t.in_view[t.cams.index(self.cams[1])]
        model = self.calibrator.add(z1[ok], z2[ok])
        if model is not None:
            self.model = model
            self.log.info("cross-view calibration from %d frames (%d rows kept): sigma scale %s, R12 %s",
                          self.calibrator.frames, model.n_samples, np.round(model.scale, 3).tolist(),
                          np.round(model.r12, 3).tolist())

    # ------------------------------------------------------------------ the tick
    def estimate(self, tick: StereoInput, dets: dict[str, list[Detection2D]], human: str, source: str) -> Pose3D:
        """The pose of ``human`` at this tick; ``source`` is the detector backend's tag (kept even when
        nobody was detected, so a simulated run is never mistaken for a real one)."""
        d1, d2 = best(dets.get(self.cams[0], [])), best(dets.get(self.cams[1], []))
        return self.estimate_pair(tick, d1, d2, human, source)

    def estimate_pair(self, tick: StereoInput, d1: Detection2D | None, d2: Detection2D | None, human: str,
                      source: str, extra_reasons: tuple[str, ...] = ()) -> Pose3D:
        """The pose from one person's detection in each view (either may be None: missing_person);
        ``extra_reasons`` (e.g. from the cross-view association) make a pose with joints OOD."""
        views = [d for d in (d1, d2) if d is not None]
        scores = [d.ood_score for d in views if d.ood_score is not None]
        score = max(scores) if scores else None
        if d1 is None or d2 is None:
            missing = [c for c, d in zip(self.cams, (d1, d2)) if d is None]
            return self.ood_pose(tick, human, source, "missing_person", score, detail=f"no person in {missing}")
        self._calibrate(tick, d1, d2)
        t0 = time.perf_counter()
        c1, c2 = self.model.scale_covariances(d1.cov, d2.cov)
        uv1, c1 = undistort_with_cov(d1.keypoints, c1, self.cam1.K, self.cam1.dist)
        uv2, c2 = undistort_with_cov(d2.keypoints, c2, self.cam2.K, self.cam2.dist)
        reasons = sorted({d.ood_reason or "detector_ood" for d in views if d.ood} | set(extra_reasons))
        sigma_c = input_covariance(c1, c2, self.model.r12)
        try:
            X, C = triangulate_with_input_cov(self.P1, self.P2, uv1, uv2, sigma_c, eps=self.s.eps_m)
        except np.linalg.LinAlgError:  # degenerate geometry (rays parallel): no point at all
            return self.ood_pose(tick, human, source, ",".join(reasons + ["triangulation_singular"]), score)
        self.tri_s.append(time.perf_counter() - t0)
        del self.tri_s[:-2000]
        check = check_triangulation(X, C, projective_depths(self.P1, self.P2, X), self.s.max_abs_m, self.s.max_std_m)
        if not check.ok:  # no joints at all: nothing absurd or non-finite leaves this service
            return self.ood_pose(tick, human, source, ",".join(reasons + [f"triangulation_{check.reason}"]), score)
        confident = np.minimum(d1.confidence, d2.confidence) >= self.s.min_confidence  # NaN counts as low
        if not confident.all():
            reasons.append("low_confidence")
        if self.s.view_disagreement_chi2 > 0:
            q = epipolar_chi2(self.F, uv1, uv2, sigma_c)
            if (q[confident] > self.s.view_disagreement_chi2).any():
                reasons.append("views_disagree")
                self.log.debug("pose seq=%d views disagree: epipolar chi2 max %.1f > %.1f", tick.seq,
                               float(np.nanmax(q[confident])), self.s.view_disagreement_chi2)
        try:
            pose = validate(Pose3D, dict(seq=tick.seq, stamp=tick.stamp, human=human, joints=X, covs=C,
                                         ood=bool(reasons), ood_score=score, ood_reason=",".join(reasons), source=source))
        except WireError as err:  # e.g. a covariance the contract refuses: never publish it as valid
            return self.ood_pose(tick, human, source, f"invalid_{err.reason}", score, detail=err.detail)
        if pose.ood:
            self.counters.inc("ood." + pose.ood_reason)
        return pose

    def ood_pose(self, tick: StereoInput, human: str, source: str, reason: str, score: float | None, detail: str = "") -> Pose3D:
        self.counters.inc("ood." + reason)
        if detail:
            self.log.debug("pose seq=%d OOD %s: %s", tick.seq, reason, detail)
        return Pose3D(seq=tick.seq, stamp=tick.stamp, human=human, joints=None, covs=None, ood=True,
                      ood_score=score, ood_reason=reason, source=source)

    def triangulation_ms(self) -> tuple[float, float]:
        """p50 / p99 of recent per-frame triangulation times (ms)."""
        if not self.tri_s:
            return 0.0, 0.0
        a = np.asarray(self.tri_s) * 1e3
        return float(np.percentile(a, 50)), float(np.percentile(a, 99))

