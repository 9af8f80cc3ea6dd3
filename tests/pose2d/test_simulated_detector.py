"""The simulated detector: tagging, noise model against its own reported sigma, OOD schedule and events."""
from __future__ import annotations

import logging
import re
import time

import numpy as np

from services.pose2d.config import Pose2DSettings
from services.pose2d.cross_view import estimate_cross_view, normalised_residuals
from services.pose2d.detector import StereoInput
from services.pose2d.simulated_detector import SimulatedDetector, _Person, start_probability
from services.pose2d.stereo_pose import StereoPoseEstimator
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, rig, sim_truth

QUIET = dict(offset_std_m=0.0, offset_frame_std_m=0.0, frame_log_sigma=0.0, ood_rate=0.0)


def _run(settings, frames, calib=None, moving=False):
    calib = calib or rig()
    det = SimulatedDetector(settings, calib)
    rng = np.random.default_rng(99)
    t0 = time.time() - frames * 0.04
    for k in range(frames):
        J = STANDING + (rng.normal(0, 0.2, 3) * [1, 1, 0] if moving else 0.0)
        tr = sim_truth(calib, J, k, stamp=t0 + 0.04 * k)
        tick = StereoInput(tr.stamp, tr.seq, ("left", "right"), truth=tr)
        yield tr, tick, det.detect(tick)


def test_tagged_simulated_and_banner(caplog):
    with caplog.at_level(logging.WARNING):
        out = [d for _, _, ds in _run(Pose2DSettings(), 20) for v in ds.values() for d in v]
    assert out and all(d.source == "simulated" for d in out)
    assert any("SIMULATED 2D DETECTOR" in r.message for r in caplog.records)


def test_residuals_match_reported_sigma_and_are_heteroscedastic():
    z, sig = [], []
    for tr, _, ds in _run(Pose2DSettings(**QUIET), 1500):
        d = ds["left"][0]
        z.append(normalised_residuals(d.keypoints, tr.joints2d[0], d.cov))
        sig.append(np.sqrt(d.cov[:, 0, 0]))
    z, sig = np.array(z), np.array(sig)
    # 1500 samples per joint and axis: the std of z is 1 within ~2 % (sampling), allow 6 %
    assert np.allclose(z.std(axis=0), 1.0, atol=0.06)
    assert sig[0, 7] > 3 * sig[0, 0]  # hips (COCO kappa 0.107) much noisier than the head (0.026)


def test_miscalibrated_sigma_is_reported_smaller():
    z = [normalised_residuals(ds["right"][0].keypoints, tr.joints2d[1], ds["right"][0].cov)
         for tr, _, ds in _run(Pose2DSettings(**QUIET, sigma_miscal=0.7), 800)]
    assert abs(np.array(z).std() - 1 / 0.7) < 0.06


def test_event_schedule_rate_and_durations():
    s = Pose2DSettings(ood_rate=0.05, event_frames_min=3, event_frames_max=12)
    det = SimulatedDetector(s, rig())
    p = _Person(1, "h0", 0.0)
    on, runs, cur = 0, [], 0
    n = 200_000
    for _ in range(n):
        ev = det._step_event(p, ("left", "right"))
        on += ev is not None
        if ev is not None:
            cur += 1
            if ev.frames_left == 0:
                runs.append(cur)
                cur = 0
    # 200k frames, ~1.3k events: std of the fraction ~0.0015
    assert abs(on / n - 0.05) < 0.006
    assert min(runs) >= 3 and max(runs) <= 12
    assert start_probability(0.0, 5) == 0.0


def test_every_event_is_logged_flagged_and_reaches_the_pose(caplog):
    calib = rig()
    s = Pose2DSettings(ood_rate=0.3, seed=5)
    est = StereoPoseEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    kinds = set()
    with caplog.at_level(logging.INFO, logger="services.pose2d.simulated_detector"):
        results = []
        for tr, tick, ds in _run(s, 400, calib):
            results.append((tr.seq, ds, est.estimate(tick, ds, "h0", "simulated")))
    logged = {int(m.group(1)): m.group(2) for r in caplog.records
              if (m := re.match(r"sim OOD event seq=(\d+) .*?: (\w+)", r.getMessage()))}
    assert len(logged) > 50
    for seq, ds, pose in results:
        flagged = any(not v or v[0].ood for v in ds.values())
        assert flagged == (seq in logged), seq
        if seq in logged:
            kinds.add(logged[seq])
            assert pose.ood and logged[seq] in pose.ood_reason
            assert pose.source == "simulated"
    assert kinds == {"sim_occlusion", "missing_person", "lr_swap"}


def test_occlusion_displaces_joints_with_overconfident_sigma():
    s = Pose2DSettings(**{**QUIET, "ood_rate": 0.3}, alpha=0.02, event_types=["sim_occlusion"])
    seen = 0
    for tr, _, ds in _run(s, 300):
        for c, v in ds.items():
            d = v[0]
            err = np.linalg.norm(d.keypoints - tr.joints2d[tr.cams.index(c)], axis=1)
            if d.ood:
                hit = err > 10
                seen += 1
                assert hit.any() and (err[hit] >= 29).all() and (err[hit] <= 101).all()
                # reported std is tiny against the displacement: the dangerous, over-confident case
                assert (np.sqrt(d.cov[hit, 0, 0]) < 0.1 * err[hit]).all()
            else:
                assert err.max() < 10
    assert seen > 20


def test_missing_person_gives_ood_pose_without_joints():
    calib = rig()
    s = Pose2DSettings(ood_rate=0.3, event_types=["missing_person"])
    est = StereoPoseEstimator(calib, s, Counters())
    n = 0
    for _tr, tick, ds in _run(s, 200, calib):
        if any(not v for v in ds.values()):
            pose = est.estimate(tick, ds, "h0", "simulated")
            assert pose.ood and pose.joints is None and pose.covs is None and pose.ood_reason == "missing_person"
            n += 1
    assert n > 10


def test_shared_3d_offset_gives_cross_view_correlation():
    def r12(offset_frame):
        rows = []
        s = Pose2DSettings(**{**QUIET, "offset_frame_std_m": offset_frame}, alpha=0.1)
        for tr, _, ds in _run(s, 600):
            z = [normalised_residuals(ds[c][0].keypoints, tr.joints2d[i], ds[c][0].cov) for i, c in enumerate(tr.cams)]
            rows.append(np.concatenate(z, axis=1))
        return estimate_cross_view(np.concatenate(rows)).r12
    assert np.abs(r12(0.03)).max() > 0.3
    assert np.abs(r12(0.0)).max() < 0.05  # independent views: ~0 within sampling noise (7.8k rows)


def test_person_outside_a_view_is_not_detected_there_and_the_other_view_is_unchanged():
    """No joint in the image: no detection (a real detector sees nothing), and the random stream of the
    other views stays the same, so the rest of a simulation does not move."""
    calib = rig()
    s = Pose2DSettings(seed=3, ood_rate=0.0)
    a, b = SimulatedDetector(s, calib), SimulatedDetector(s, calib)
    t0 = time.time() - 1.0
    for k in range(20):
        tr = sim_truth(calib, STANDING, k, stamp=t0 + 0.04 * k)
        gone = tr.model_copy(update={"in_view": np.stack([tr.in_view[0], np.zeros_like(tr.in_view[1])])})
        da = a.detect(StereoInput(tr.stamp, k, ("left", "right"), truth=tr))
        db = b.detect(StereoInput(tr.stamp, k, ("left", "right"), truth=gone))
        assert len(da["right"]) == 1 and db["right"] == []
        assert len(db["left"]) == 1 and np.array_equal(da["left"][0].keypoints, db["left"][0].keypoints)
