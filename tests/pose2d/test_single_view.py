"""A person seen in one view only keeps its track (and so its occupancy key) while a camera still sees it."""
from __future__ import annotations

import time

import numpy as np
import pytest

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.single_view import GuardZone, ViewRay, viewing_ray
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


# ---- a person seen in one view only whom no track explains: provisional track (guard zone)

def test_guard_zone_parse_and_ray_test():
    assert GuardZone.parse("").crossed_by(ray_through([50.0, 0.0, 1.0]))  # unbounded: every ray
    z = GuardZone.parse("-1, -1, 0, 1, 1, 2")
    assert z.crossed_by(ray_through([0.0, 0.0, 1.0]))
    assert z.crossed_by(ray_through([0.9, 0.5, 1.9]))
    assert not z.crossed_by(ray_through([3.0, 0.0, 1.0]))  # passes 2 m beside the box
    assert not z.crossed_by(ViewRay("cam", np.array([0.0, -4.0, 1.0]), np.array([0.0, -1.0, 0.0])))  # box behind
    assert z.crossed_by(ViewRay("cam", np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])))  # starts inside
    assert not z.crossed_by(ViewRay("cam", np.array([0.0, -4.0, 3.0]), np.array([0.0, 1.0, 0.0])))  # parallel, above
    for bad in ("1 2 3", "0 0 0 1 1 nan", "0 0 0 -1 1 1", "a b c d e f"):
        with pytest.raises(ValueError):
            GuardZone.parse(bad)
    with pytest.raises(ValueError, match="guard zone"):
        Pose2DSettings(single_view_zone="0 0 0 1 1")


def test_unexplained_ray_starts_a_provisional_track_that_expires():
    tr = PersonTracker(gate_m=0.5, gate_speed_mps=2.5, expire_s=1.0, guard=GuardZone())
    p = np.array([0.5, 0.0, 1.0])
    step = tr.step(0.0, [], [ray_through(p)])
    (pid,) = step.provisional_started
    assert step.provisional == [pid] and step.ids == [] and not tr.tracks
    for t in np.arange(0.04, 2.0, 0.04):  # the same person walking slowly sideways, one view only
        step = tr.step(float(t), [], [ray_through(p + [0.5 * t, 0.0, 0.0])])
        assert step.provisional == [pid] and not step.provisional_started
    assert tr.live_ids() == [pid]
    assert tr.step(2.0 + 0.9, []).provisional == [pid]  # unseen, not yet expired: still published
    step = tr.step(2.0 + 1.1, [])
    assert step.expired == [pid] and not step.provisional and tr.live_ids() == []


def test_provisional_id_passes_to_the_triangulated_person():
    tr = PersonTracker(gate_m=0.5, gate_speed_mps=2.5, expire_s=1.0, guard=GuardZone())
    p = np.array([0.5, 1.0, 1.0])
    (pid,) = tr.step(0.0, [], [ray_through(p)]).provisional_started
    tr.step(0.04, [], [ray_through(p)])
    far = np.array([-2.0, 1.0, 1.0])  # someone else, 2.5 m off the ray: a new id
    step = tr.step(0.08, [Observation(far), Observation(p + [0.05, 0.3, 0.0])])  # 0.3 m further along the ray
    assert step.ids[1] == pid and step.promoted == [pid] and step.ids[0] not in (pid, None)
    assert step.started == [step.ids[0]] and not step.provisional and not tr.provisional
    assert tr.tracks[pid].created == 0.0
    assert tr.step(0.12, [Observation(p)]).ids == [pid]  # an ordinary track from now on


def test_rays_that_explain_a_track_or_miss_the_zone_start_nothing():
    z = GuardZone(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0]))
    tr = PersonTracker(gate_m=0.5, gate_speed_mps=2.5, expire_s=1.0, guard=z)
    a = np.array([0.0, 0.0, 1.0])
    (ida,) = tr.step(0.0, [Observation(a)]).ids
    step = tr.step(0.04, [Observation(a)], [ray_through(a + [0.1, 0.0, 0.0])])  # a 2nd detection of A
    assert step.ids == [ida] and not step.provisional_started and step.outside_zone == 0
    step = tr.step(0.08, [Observation(a)], [ray_through([4.0, 0.0, 1.0])])  # someone far outside the zone
    assert not step.provisional_started and step.outside_zone == 1 and not tr.provisional
    off = PersonTracker(gate_m=0.5, gate_speed_mps=2.5, expire_s=1.0)  # no guard: the old behaviour
    step = off.step(0.0, [], [ray_through(a)])
    assert not step.provisional_started and step.unguarded == 1 and off.live_ids() == []


def test_person_first_seen_in_one_view_publishes_ood_then_keeps_the_id():
    calib = rig(distance=4.0, baseline=2.0)
    s = Pose2DSettings(ood_rate=0.0, track_expire_s=1.0)
    est = MultiPersonEstimator(calib, s, Counters())
    det = SimulatedDetector(s, calib)
    one_view = range(0, 40)  # 1.6 s in the left view only, from the first frame
    t0 = time.time() - 100
    poses = []
    for k in range(80):
        stamp = t0 + k * DT
        b = sim_truth(calib, STANDING + np.array([0.9 - 0.01 * k, 0.3, 0.0]), k, stamp, human="pb")
        if k in one_view:
            b = b.model_copy(update={"in_view": np.stack([b.in_view[0], np.zeros_like(b.in_view[1])])})
        tick = StereoInput(stamp, k, est.cams, truths=(b,))
        poses.append({p.human: p for p in est.estimate(tick, det.detect(tick), "simulated")})
    (pid,) = set(poses[0])
    assert all(set(pk) == {pid} for pk in poses)  # one id from the first frame on, never a second
    assert all(poses[k][pid].ood and poses[k][pid].ood_reason == "single_view" and poses[k][pid].joints is None
               for k in one_view)
    assert all(not poses[k][pid].ood for k in range(42, 80))  # triangulated: valid under the same id
    c = est.counters
    assert c.get("tracking.provisional_started") == 1 and c.get("tracking.promoted") == 1
    assert c.get("tracking.started") == 0 and c.get("ood.single_view") == len(one_view)


def test_guard_off_or_zone_elsewhere_publishes_nobody_for_a_one_view_person():
    calib = rig(distance=4.0, baseline=2.0)
    for s in (Pose2DSettings(ood_rate=0.0, single_view_guard=False),
              Pose2DSettings(ood_rate=0.0, single_view_zone="5 5 0 6 6 2")):
        est = MultiPersonEstimator(calib, s, Counters())
        det = SimulatedDetector(s, calib)
        for k in range(10):
            b = sim_truth(calib, STANDING + np.array([0.9, 0.3, 0.0]), k, time.time() - 10 + k * DT, human="pb")
            b = b.model_copy(update={"in_view": np.stack([b.in_view[0], np.zeros_like(b.in_view[1])])})
            tick = StereoInput(b.stamp, k, est.cams, truths=(b,))
            assert est.estimate(tick, det.detect(tick), "simulated") == []
        if s.single_view_guard:
            assert est.counters.get("tracking.single_view_outside_zone") == 10


def test_ray_to_ray_distance():
    a = ViewRay("a", np.array([0.0, -4.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    b = ViewRay("b", np.array([4.0, 0.0, 1.5]), np.array([-1.0, 0.0, 0.0]))
    assert a.distance_to_ray(b) == pytest.approx(0.5) and b.distance_to_ray(a) == pytest.approx(0.5)
    behind = ViewRay("b", np.array([4.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))  # looks away: meet behind it
    assert a.distance_to_ray(behind) == pytest.approx(4.0)  # its origin to a's line
    parallel = ViewRay("b", np.array([1.0, -4.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    assert a.distance_to_ray(parallel) == pytest.approx(1.0)


def test_the_other_camera_sights_the_same_provisional_track_and_a_triangulated_person_absorbs_it():
    tr = PersonTracker(gate_m=0.5, gate_speed_mps=2.5, expire_s=1.0, guard=GuardZone())
    p = np.array([0.5, 1.0, 1.0])
    right_cam = np.array([1.0, -4.0, 1.2])

    def left(q):
        return ray_through(q, origin=(-1.0, -4.0, 1.2))

    def right(q):
        return ViewRay("right", right_cam, (q - right_cam) / np.linalg.norm(q - right_cam))

    (pid,) = tr.step(0.0, [], [left(p)]).provisional_started
    step = tr.step(0.04, [], [right(p + [0.05, 0.0, 0.0])])  # the other view, association failed: same person
    assert step.provisional == [pid] and not step.provisional_started
    step = tr.step(0.08, [], [left(p), right(p)])
    assert step.provisional == [pid] and not step.provisional_started
    # someone the right view sees elsewhere (63 deg off p's ray, its ray meets the left one behind the cameras)
    q = np.array([5.0, -2.0, 1.0])
    (qid,) = tr.step(0.12, [], [left(p), right(q)]).provisional_started
    a = np.array([-2.0, 0.0, 1.0])
    step = tr.step(0.16, [Observation(a)], [left(p), right(q)])
    (aid,) = step.started  # a third person, triangulated at once
    assert tr.live_ids() == sorted([aid, pid, qid])
    step = tr.step(0.2, [Observation(a), Observation(p)], [right(q)])
    assert step.ids == [aid, pid] and step.promoted == [pid] and qid in step.provisional
    t, target = 0.2, np.array([3.0, -3.0, 1.1])  # on q's ray: a walks there at 7.5 m/s
    while not step.merged:
        t += 0.04
        a = a + np.clip(target - a, -0.3, 0.3)
        step = tr.step(t, [Observation(a), Observation(p)], [right(q)])
        assert step.ids == [aid, pid] and t < 1.0
    assert step.merged == [qid] and tr.live_ids() == sorted([aid, pid])


def test_a_pair_whose_triangulation_fails_stops_the_robot_instead_of_vanishing():
    """Both views see B but B's triangulation fails its checks (here: beyond ``max_abs_m``), while A is
    tracked. B used to be dropped (counted unaccounted only), so a shield decided on A alone; now B's two
    viewing rays start a provisional track like a one-view person's, published OOD ``single_view``."""
    calib = rig(distance=4.0, baseline=2.0)
    a_at, b_at = np.array([-0.6, 0.0, 0.0]), np.array([0.6, 3.4, 0.0])  # B: |y| > max_abs_m = 3.2
    for guard in (True, False):
        s = Pose2DSettings(ood_rate=0.0, max_abs_m=3.2, single_view_guard=guard, cross_view="fixed")
        est = MultiPersonEstimator(calib, s, Counters())
        det = SimulatedDetector(s, calib)
        t0 = time.time() - 100
        for k in range(20):
            truths = (sim_truth(calib, STANDING + a_at, k, t0 + k * DT, human="pa"),
                      sim_truth(calib, STANDING + b_at, k, t0 + k * DT, human="pb"))
            assert all(t.in_view.all() for t in truths)  # both people fully in both views
            tick = StereoInput(t0 + k * DT, k, est.cams, truths=truths)
            poses = est.estimate(tick, det.detect(tick), "simulated")
        assert est.counters.get("tracking.dropped") >= 19  # B never triangulates
        valid = [p for p in poses if not p.ood]
        assert len(valid) == 1 and np.linalg.norm(valid[0].joints.mean(0) - (STANDING + a_at).mean(0)) < 0.15
        if guard:
            (b,) = [p for p in poses if p.ood]
            assert b.ood_reason == "single_view" and est.unaccounted == 0
            assert est.counters.get("tracking.failed_pair_rays") >= 38
        else:  # no guard: nothing published for B, and the roster says B's detections reached no id (one
            # of B's rays passes within the gate of A, who then explains it)
            assert len(poses) == 1 and est.unaccounted >= 1
