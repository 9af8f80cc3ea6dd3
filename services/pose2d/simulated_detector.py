"""SIMULATED 2D detector: keypoints from simulator ground truth plus synthetic noise (notes §3.5).

It never sees pixels. Per view and joint it reports sigma_j = kappa_j * sqrt(box area) * alpha, times a
per-frame log-normal factor (image quality), and draws the residual as sigma_j * z (unit variance).
A per-subject, per-joint 3D offset (plus a per-frame 3D component) is projected into both views,
giving the true cross-view residual correlation the calibration step (cross_view.py) estimates; the
reported sigma leaves it out, as a real detector's would. Seeded OOD events (occlusion with an
over-confident sigma, missing person, left/right swap) last several frames, are logged every frame and
flagged on the detection, with a simulated OOD score. Every output has ``source='simulated'``.
"""
from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass

import cv2
import numpy as np

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from shared.joints import JOINT_NAMES, MIRROR_PAIRS, NUM_JOINTS
from shared.messages import Calibration, CameraModel, SimTruth

SOURCE = "simulated"

# COCO OKS per-keypoint constants (Ronchi & Perona 2017; ultralytics OKS_SIGMA = these / 10), mapped to
# our 13 joints: nose for head, then shoulders, elbows, wrists, hips, knees, ankles (left = right).
_COCO_OKS = {"head": 0.026, "shoulder": 0.079, "elbow": 0.072, "wrist": 0.062, "hip": 0.107, "knee": 0.087, "ankle": 0.089}
KAPPA = np.array([_COCO_OKS[n.split("_")[-1]] for n in JOINT_NAMES])

# Joint groups an occluder (a box, an arm of a co-worker, the robot) hides together.
OCCLUSION_GROUPS: tuple[tuple[int, ...], ...] = ((0,), (1, 3, 5), (2, 4, 6), (3, 5), (4, 6), (7, 9, 11), (8, 10, 12))
CONF_VISIBLE = 0.95
CONF_OUT_OF_VIEW = 0.0
# Simulated stand-in for an SLU_2D score in [0, 1]: Beta(2, 8) (mean 0.2) in distribution, Beta(8, 2)
# (mean 0.8) during an event. Not calibrated; only lets downstream plumbing carry a score.
SCORE_IN = (2.0, 8.0)
SCORE_OOD = (8.0, 2.0)

log = logging.getLogger(__name__)


@dataclass
class SimEvent:
    """One scheduled OOD event of one person: kind, affected views, remaining frames, parameters."""

    kind: str
    cams: tuple[str, ...]
    frames_left: int
    joints: tuple[int, ...] = ()
    shift_px: np.ndarray | None = None  # [len(joints), 2]

    def describe(self) -> str:
        extra = ""
        if self.kind == "sim_occlusion" and self.shift_px is not None:
            mags = np.linalg.norm(self.shift_px, axis=1)
            extra = f" joints={[JOINT_NAMES[j] for j in self.joints]} shift={mags.min():.0f}-{mags.max():.0f}px"
        return f"{self.kind} cams={list(self.cams)} frames_left={self.frames_left}{extra}"


def start_probability(rate: float, mean_len: float) -> float:
    """Per-idle-frame start probability p so that the long-run fraction of event frames is ``rate``.

    Idle runs are geometric on {0, 1, ...} with mean (1 - p)/p and events last mean_len frames, so
    rate = L p / (L p + 1 - p), i.e. p = rate / (L (1 - rate) + rate)."""
    if rate <= 0:
        return 0.0
    return rate / (mean_len * (1.0 - rate) + rate)


def unit_noise(rng: np.random.Generator, kind: str, shape: tuple[int, ...]) -> np.ndarray:
    """Zero-mean, unit-variance residuals of the chosen law."""
    if kind == "gaussian":
        return rng.standard_normal(shape)
    if kind == "laplace":
        return rng.laplace(0.0, 1.0 / np.sqrt(2.0), shape)
    if kind == "student_t":
        df = 5.0
        return rng.standard_t(df, shape) * np.sqrt((df - 2.0) / df)
    raise ValueError(f"noise law {kind!r} unknown")


def project(cam: CameraModel, X: np.ndarray) -> np.ndarray:
    """World points [N, 3] -> distorted pixels [N, 2] with OpenCV's camera model."""
    rvec, _ = cv2.Rodrigues(cam.R)
    uv, _ = cv2.projectPoints(np.asarray(X, np.float64).reshape(-1, 1, 3), rvec, cam.t.astype(np.float64), cam.K, cam.dist)
    return uv.reshape(-1, 2)


def person_box(uv: np.ndarray, in_view: np.ndarray, margin: float) -> np.ndarray:
    """x0, y0, x1, y1 around the visible joints (all joints when none is visible), grown by ``margin``."""
    pts = uv[in_view] if in_view.any() else uv
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = margin * (hi - lo) + 1.0
    return np.concatenate([lo - pad, hi + pad])


class _Person:
    """Per-human state: its own seeded generator, fixed 3D offsets, and the current event."""

    def __init__(self, seed: int, human: str, offset_std_m: float) -> None:
        self.rng = np.random.default_rng([seed, zlib.crc32(human.encode())])
        self.offset = self.rng.normal(0.0, offset_std_m, (NUM_JOINTS, 3))
        self.event: SimEvent | None = None


class SimulatedDetector:
    """Detector2D backend on simulator ground truth (``tick.truth``), never on images."""

    name = "simulated"
    source = SOURCE

    def __init__(self, settings: Pose2DSettings, calibration: Calibration, logger: logging.Logger | None = None) -> None:
        self.s = settings
        self.cams = {c.cam: c for c in calibration.cameras}
        self.log = logger or log
        self._people: dict[str, _Person] = {}
        self._order_rng = np.random.default_rng([settings.seed, 0x5EED])
        self._p_start = start_probability(settings.ood_rate, 0.5 * (settings.event_frames_min + settings.event_frames_max))
        self.log.warning(
            "SIMULATED 2D DETECTOR: keypoints are simulator ground truth + synthetic noise, NOT detections "
            "on images; every output is tagged source='%s' (alpha=%.2f, ood_rate=%.3f, seed=%d)",
            SOURCE, settings.alpha, settings.ood_rate, settings.seed)

    # ------------------------------------------------------------------ events
    def _new_event(self, p: _Person, cams: tuple[str, ...]) -> SimEvent:
        rng, s = p.rng, self.s
        kind = str(rng.choice(s.event_types))
        frames = int(rng.integers(s.event_frames_min, s.event_frames_max + 1))
        one = (str(rng.choice(cams)),)
        if kind == "missing_person":
            return SimEvent(kind, cams if rng.random() < 0.5 else one, frames)
        if kind == "lr_swap":
            return SimEvent(kind, one, frames)
        joints = OCCLUSION_GROUPS[int(rng.integers(len(OCCLUSION_GROUPS)))]
        ang = rng.uniform(0, 2 * np.pi) + rng.normal(0, 0.3, len(joints))
        mag = rng.uniform(s.occlusion_px_min, s.occlusion_px_max, len(joints))
        shift = np.stack([np.cos(ang), np.sin(ang)], axis=1) * mag[:, None]
        return SimEvent(kind, one, frames, joints, shift)

    def _step_event(self, p: _Person, cams: tuple[str, ...]) -> SimEvent | None:
        if p.event is not None and p.event.frames_left <= 0:
            p.event = None
        if p.event is None and p.rng.random() < self._p_start:
            p.event = self._new_event(p, cams)
        if p.event is not None:
            p.event.frames_left -= 1
        return p.event

    # ------------------------------------------------------------------ detection
    def detect(self, tick: StereoInput) -> dict[str, list[Detection2D]]:
        """Every simulated person of the tick, per view. The people's order in each view is shuffled
        (seeded) and no detection names its person, so association cannot lean on the simulator."""
        truths = tick.all_truths
        if not truths:
            raise ValueError("the simulated detector needs simulator truth (SimTruth); it never reads images")
        out: dict[str, list[Detection2D]] = {c: [] for c in tick.cams}
        for truth in truths:
            for c, dets in self._detect_person(tick, truth).items():
                out[c].extend(dets)
        for c in tick.cams:
            if len(out[c]) > 1:
                out[c] = [out[c][i] for i in self._order_rng.permutation(len(out[c]))]
        return out

    def _detect_person(self, tick: StereoInput, truth: SimTruth) -> dict[str, list[Detection2D]]:
        missing = [c for c in tick.cams if c not in truth.cams or c not in self.cams]
        if missing:
            raise ValueError(f"cameras {missing} not in the truth ({truth.cams}) or the calibration ({list(self.cams)})")
        p = self._people.get(truth.human)
        if p is None:
            p = self._people[truth.human] = _Person(self.s.seed, truth.human, self.s.offset_std_m)
        event = self._step_event(p, tick.cams)
        if event is not None:
            self.log.info("sim OOD event seq=%d stamp=%.3f human=%s: %s", truth.seq, truth.stamp, truth.human, event.describe())
        shared_3d = p.offset + p.rng.normal(0.0, self.s.offset_frame_std_m, (NUM_JOINTS, 3))
        return {c: self._view(p, truth, c, shared_3d, event) for c in tick.cams}

    def _view(self, p: _Person, truth: SimTruth, cam: str, shared_3d: np.ndarray, event: SimEvent | None) -> list[Detection2D]:
        s, rng = self.s, p.rng
        ci = truth.cams.index(cam)
        uv_true, in_view = truth.joints2d[ci], truth.in_view[ci]
        model = self.cams[cam]
        # draw every random number of the view first, so an event does not shift the noise stream
        frame_factor = float(np.exp(rng.normal(0.0, s.frame_log_sigma)))
        z = unit_noise(rng, s.noise, (NUM_JOINTS, 2))
        affected = event is not None and cam in event.cams
        score_ab = SCORE_OOD if affected else SCORE_IN
        ood_score = float(rng.beta(*score_ab))
        if (affected and event.kind == "missing_person") or not in_view.any():
            return []  # (no joint in the image: a real detector sees nothing of the person either)
        box = person_box(uv_true, in_view, s.box_margin)
        size = float(np.sqrt(max((box[2] - box[0]) * (box[3] - box[1]), 1.0)))
        sigma = KAPPA * size * s.alpha * frame_factor  # [J] px, true std per axis
        offset_px = project(model, truth.joints + shared_3d) - project(model, truth.joints)
        uv = uv_true + offset_px + sigma[:, None] * z
        reported = sigma * s.sigma_miscal
        conf = np.where(in_view, CONF_VISIBLE, CONF_OUT_OF_VIEW)
        if affected and event.kind == "sim_occlusion":
            j = list(event.joints)
            uv[j] += event.shift_px
            reported[j] *= s.occlusion_sigma_factor  # the dangerous case: wrong and over-confident
        elif affected and event.kind == "lr_swap":
            for a, b in MIRROR_PAIRS:
                uv[[a, b]] = uv[[b, a]]
        cov = np.zeros((NUM_JOINTS, 2, 2))
        cov[:, 0, 0] = cov[:, 1, 1] = reported**2
        return [Detection2D(
            cam=cam, keypoints=uv, cov=cov, confidence=conf, box=box, score=CONF_VISIBLE, source=SOURCE,
            ood=affected, ood_reason=event.kind if affected else "", ood_score=ood_score)]
