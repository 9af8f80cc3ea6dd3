"""Cross-view association: which detection in view 1 is the same person as which in view 2.

Two views of one person satisfy the epipolar constraint joint by joint: x2^T F x1 = 0 for undistorted
pixels, F the fundamental matrix of the calibrated pair (Hartley & Zisserman 2003, Sec. 9.2.2). The
cost of a candidate pair is the median over confident joints of the symmetric point-to-epipolar-line
distance, divided by the person's image size (so one gate fits near and far people); the median
ignores a few displaced joints (occlusion). A left/right swap in one view is caught by also scoring the
mirrored view-2 skeleton: a pair that passes the gate only when mirrored is kept, corrected and flagged. When
both labellings pass, services/pose2d/left_right.py decides between them (epipolar chi-square under the 2D
covariances, the track's last valid pose, anatomy); a pair it cannot settle is kept as detected and flagged
``ambiguous``.

Two people side by side along the baseline satisfy the epipolar constraint crosswise too (the classic
ghost): the pairs' triangulated centroids are then compared with the tracks' predicted positions, so
the pairing that agrees with the tracked people wins. Hungarian assignment
(scipy.optimize.linear_sum_assignment) on the gated costs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from services.pose2d import left_right
from services.pose2d.detector import Detection2D
from services.pose2d.epipolar import block_diagonal, epipolar_distances, fundamental_matrix
from services.pose2d.left_right import MIRROR as _MIRROR
from services.pose2d.triangulation import triangulate_points, triangulate_with_input_cov, undistort_with_cov
from shared.messages import CameraModel

INFEASIBLE = 1e6
MIN_JOINTS = 4  # confident joints in both views needed to score a pair


@dataclass(frozen=True)
class ViewPair:
    """Indices of one person's detection in view 1 and view 2, its epipolar cost, whether view 2 is to be
    mirrored (a left/right swap in one view), the centroid (m) of its triangulation, whether its labelling
    is ``ambiguous`` (both pass and nothing settles which is right) and the test that chose it (``gate``: only
    one labelling passes; else left_right.choose_labelling's)."""

    i1: int
    i2: int
    cost: float
    mirrored: bool
    centroid: np.ndarray
    ambiguous: bool = False
    decided_by: str = "gate"


def _box_size(box: np.ndarray) -> float:
    return float(np.sqrt(max((box[2] - box[0]) * (box[3] - box[1]), 1.0)))


class CrossViewAssociator:
    """Pairs the people of two calibrated views (see module docstring)."""

    def __init__(self, cam1: CameraModel, cam2: CameraModel, gate: float = 0.15, min_confidence: float = 0.3,
                 track_weight: float = 0.5, track_scale_m: float = 0.5, lr_check: bool = True) -> None:
        self.cam1, self.cam2 = cam1, cam2
        self.P1, self.P2 = cam1.projection(), cam2.projection()
        self.F = fundamental_matrix(self.P1, self.P2)
        self.gate = gate
        self.min_confidence = min_confidence
        self.track_weight = track_weight
        self.track_scale_m = track_scale_m
        self.lr_check = lr_check

    def _score(self, u1: np.ndarray, u2: np.ndarray, d1: Detection2D, d2: Detection2D) -> float:
        ok = (d1.confidence >= self.min_confidence) & (d2.confidence >= self.min_confidence)
        if ok.sum() < MIN_JOINTS:
            return np.inf
        d = epipolar_distances(self.F, u1[ok], u2[ok])
        return float(np.median(d)) / (0.5 * (_box_size(d1.box) + _box_size(d2.box)))

    def associate(self, view1: list[Detection2D], view2: list[Detection2D], predicted: np.ndarray | None = None,
                  references: np.ndarray | None = None) -> tuple[list[ViewPair], list[int], list[int]]:
        """Pairs, then the unpaired indices of view 1 and view 2. ``predicted`` [T, 3]: the tracks'
        predicted centroids (m), or None / empty before any track exists; ``references`` [T, J, 3]: the
        tracks' last valid poses extrapolated to now (NaN where a track has none), for the left/right
        decision."""
        n1, n2 = len(view1), len(view2)
        if n1 == 0 or n2 == 0:
            return [], list(range(n1)), list(range(n2))
        und1 = [undistort_with_cov(d.keypoints, d.cov, self.cam1.K, self.cam1.dist) for d in view1]
        und2 = [undistort_with_cov(d.keypoints, d.cov, self.cam2.K, self.cam2.dist) for d in view2]
        epi = np.full((n1, n2), np.inf)
        is_mirror = np.zeros((n1, n2), bool)
        ambiguous = np.zeros((n1, n2), bool)
        decided = np.full((n1, n2), "gate", dtype=object)
        cents = np.zeros((n1, n2, 3))
        refs = _reference_centroids(references)
        for i, ((a, ca), da) in enumerate(zip(und1, view1)):
            for j, ((b, cb), db) in enumerate(zip(und2, view2)):
                c_plain = self._score(a, b, da, db)
                c_mirror = self._score(a, b[_MIRROR], da, mirrored(db))
                use_mirror = c_plain > self.gate >= c_mirror
                if self.lr_check and max(c_plain, c_mirror) <= self.gate:
                    X, C = triangulate_with_input_cov(self.P1, self.P2, a, b, block_diagonal(ca, cb))
                    Xm = triangulate_points(self.P1, self.P2, a, b[_MIRROR])
                    sums = left_right.epipolar_sums(self.F, a, ca, da.confidence, b, cb, db.confidence,
                                                    self.min_confidence)
                    label, decided[i, j] = left_right.choose_labelling(
                        sums, X, C, Xm, _nearest_reference(X, refs, self.track_scale_m))
                    use_mirror, ambiguous[i, j] = label == "mirrored", label == "ambiguous"
                    if use_mirror:
                        X = Xm
                else:
                    X = triangulate_points(self.P1, self.P2, a, b[_MIRROR] if use_mirror else b)
                epi[i, j] = c_mirror if use_mirror else c_plain
                is_mirror[i, j] = use_mirror
                cents[i, j] = np.median(X, axis=0) if np.isfinite(X).all() else np.nan
        cost = epi / self.gate
        if predicted is not None and len(predicted):
            dist = np.linalg.norm(cents[:, :, None, :] - np.asarray(predicted)[None, None], axis=-1).min(axis=-1)
            cost = cost + self.track_weight * np.minimum(np.nan_to_num(dist, nan=np.inf) / self.track_scale_m, 1.0)
        feasible = (epi <= self.gate) & np.isfinite(cents).all(axis=-1)
        rows, cols = linear_sum_assignment(np.where(feasible, cost, INFEASIBLE))
        pairs = [ViewPair(int(i), int(j), float(epi[i, j]), bool(is_mirror[i, j]), cents[i, j], bool(ambiguous[i, j]),
                          str(decided[i, j])) for i, j in zip(rows, cols) if feasible[i, j]]
        used1, used2 = {p.i1 for p in pairs}, {p.i2 for p in pairs}
        return pairs, [i for i in range(n1) if i not in used1], [j for j in range(n2) if j not in used2]


def _reference_centroids(references: np.ndarray | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(pose [J, 3], median centroid [3]) of each reference with a finite joint."""
    out = []
    for ref in [] if references is None else references:
        ok = np.isfinite(ref).all(axis=1)
        if ok.any():
            out.append((ref, np.median(ref[ok], axis=0)))
    return out


def _nearest_reference(X: np.ndarray, refs: list[tuple[np.ndarray, np.ndarray]], within_m: float) -> np.ndarray | None:
    """The reference pose whose centroid is nearest the candidate's (joints [J, 3]), if within ``within_m``;
    the coordinate-wise median centroid barely moves under a left/right swap."""
    if not refs or not np.isfinite(X).all():
        return None
    c = np.median(X, axis=0)
    d = [float(np.linalg.norm(rc - c)) for _, rc in refs]
    k = int(np.argmin(d))
    return refs[k][0] if d[k] <= within_m else None


def mirrored(d: Detection2D) -> Detection2D:
    """The detection with left and right joints exchanged (confidence and covariance follow their joints)."""
    return Detection2D(cam=d.cam, keypoints=d.keypoints[_MIRROR], cov=d.cov[_MIRROR], confidence=d.confidence[_MIRROR],
                       box=d.box, score=d.score, source=d.source, ood=d.ood, ood_reason=d.ood_reason,
                       ood_score=d.ood_score)
