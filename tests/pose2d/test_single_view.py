"""A person seen in one view only keeps its track (and so its occupancy key) while a camera still sees it."""
from __future__ import annotations

import time

import numpy as np
import pytest

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.single_view import ViewRay, viewing_ray
from services.pose2d.tracking import Observation, PersonTracker
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, project, rig, sim_truth

DT = 0.04


def ray_through(point, origin=(0.0, -4.0, 1.2)):
    o = np.asarray(origin, float)
    d = np.asarray(point, float) - o
    return ViewRay("cam", o, d / np.linalg.norm(d))


def test_ray_distance():
    r = ViewRay("cam", np.zeros(3), np.array([0.0, 1.0, 0.0]))
    assert r.distance([0.0, 3.0, 0.0]) == pytest.approx(0.0)
    assert r.distance([0.4, 3.0, -0.3]) == pytest.approx(0.5)
    assert r.distance([0.0, -2.0, 0.0]) == pytest.approx(2.0)  # behind the camera: distance to its centre


def test_viewing_ray_passes_through_the_person():
    calib = rig(distance=4.0, baseline=2.0)
    cam = calib.cameras[0]
    joints = STANDING + np.array([0.6, 0.5, 0.0])
    uv = project(cam, joints)
    det = Detection2D(cam=cam.cam, keypoints=uv, cov=np.tile(np.eye(2), (13, 1, 1)), confidence=np.ones(13),
                      box=np.array([*uv.min(0), *uv.max(0)]), score=1.0, source="test")
    ray = viewing_ray(cam, det, 0.3)
    assert ray.distance(np.median(joints, axis=0)) < 0.15
    assert ray.distance(np.median(joints, axis=0) + np.array([1.0, 0.0, 0.0])) > 0.8
    weak = Detection2D(cam=cam.cam, keypoints=uv, cov=det.cov, confidence=np.r_[np.ones(3), np.zeros(10)],
                       box=det.box, score=1.0, source="test")
    assert viewing_ray(cam, weak, 0.3) is None  # 3 confident joints: too few to place a ray


def test_tracker_ray_keeps_the_nearest_track_past_expiry():
    tr = PersonTracker(gate_m=0.5, gate_speed_mps=2.5, expire_s=1.0)
    a, b = np.array([0.0, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    ids = tr.step(0.0, [Observation(a), Observation(b)]).ids
    assert tr.step(0.5, [], [ray_through([5.0, 0.0, 1.0])]).single_view == []  # 3.5 m away: gate 1.75 m
    for t in np.arange(0.6, 3.0, 0.1):  # a ray through A only, long past the 1.0 s expiry
        step = tr.step(float(t), [], [ray_through(a + [0.05, 0.0, 0.0])])
        assert step.single_view == [ids[0]]
    assert ids[0] in tr.tracks and ids[1] not in tr.tracks  # B expired after 1.0 s, A still sighted
    step = tr.step(3.0 + 1.05, [])  # no ray any more: A expires 1.0 s after its last sighting
    assert step.expired == [ids[0]] and not tr.tracks


def test_person_in_one_view_keeps_its_id_then_expires_when_gone_from_both():
    calib = rig(distance=4.0, baseline=2.0)
    s = Pose2DSettings(ood_rate=0.0, track_expire_s=1.0)
    est = MultiPersonEstimator(calib, s, Counters())
    det = SimulatedDetector(s, calib)
    one_view, both_again, gone = range(30, 90), range(90, 105), range(105, 150)  # 2.4 s in the left view only
    t0 = time.time() - 100
    poses = []
    for k in range(150):
        stamp = t0 + k * DT
        truths = [sim_truth(calib, STANDING + np.array([-0.9, 0.0, 0.0]), k, stamp, human="pa")]
        b = sim_truth(calib, STANDING + np.array([0.9, 0.3, 0.0]), k, stamp, human="pb")
        if k in one_view:
            b = b.model_copy(update={"in_view": np.stack([b.in_view[0], np.zeros_like(b.in_view[1])])})
        if k not in gone:
            truths.append(b)
        tick = StereoInput(stamp, k, est.cams, truths=tuple(truths))
        poses.append({p.human: p for p in est.estimate(tick, det.detect(tick), "simulated")})
    (ida,) = {h for h, p in poses[0].items() if p.joints is not None and p.joints[:, 0].mean() < 0}
    (idb,) = set(poses[0]) - {ida}
    assert all(ida in pk and not pk[ida].ood for pk in poses)
    assert all(idb in poses[k] and poses[k][idb].ood and poses[k][idb].ood_reason == "missing_person" for k in one_view)
    assert est.counters.get("tracking.single_view") >= len(one_view) - 2
    assert all(not poses[k][idb].ood for k in both_again[2:])  # back in both views: the same id, valid
    missing = [k for k in gone if idb in poses[k]]
    assert 23 <= len(missing) <= 26 and missing == list(range(105, 105 + len(missing)))  # expires ~1.0 s later
    assert est.counters.get("tracking.expired") == 1
