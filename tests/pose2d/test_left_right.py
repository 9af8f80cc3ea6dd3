"""A left/right swap in one view (services/pose2d/left_right.py): found, undone and flagged, never a valid
pose a metre off; clean views are not flagged. Oracle: the simulator's / the rig's true joints."""
from __future__ import annotations

import time

import numpy as np

from services.camera.rig import calibration, sim_rig
from services.camera.simulation.scene import build_scene
from services.camera.simulation.truth import sim_truth as scene_truth
from services.pose2d import left_right
from services.pose2d.association import mirrored
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detection2D, StereoInput
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.tracking import Observation, PersonTracker
from shared.joints import NUM_JOINTS
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, project, rig

DT = 0.04


def _det(cam: str, uv: np.ndarray, sigma: float = 3.0) -> Detection2D:
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    return Detection2D(cam=cam, keypoints=uv, cov=np.tile(np.eye(2) * sigma**2, (NUM_JOINTS, 1, 1)),
                       confidence=np.full(NUM_JOINTS, 0.95), box=box, score=0.9, source="test")


def _estimate(calib, uv1, uv2, lr_check=True, est=None, stamp=None):
    s = Pose2DSettings(cross_view="fixed", lr_check=lr_check)
    est = est or MultiPersonEstimator(calib, s, Counters())
    c1, c2 = calib.cameras
    (pose,) = est.estimate(StereoInput(time.time() if stamp is None else stamp, 1, est.cams),
                           {c1.cam: [_det(c1.cam, uv1)], c2.cam: [_det(c2.cam, uv2)]}, "test")
    return pose, est


def test_frontal_swap_on_a_side_by_side_rig_is_undone_by_anatomy():
    """Left and right joints at equal heights: both labellings satisfy the epipolar constraint, and the
    previous rule published the swapped triangulation as valid, up to 1.8 m off."""
    calib = rig(distance=3.0, baseline=1.5)
    c1, c2 = calib.cameras
    rng = np.random.default_rng(4)
    uv1 = project(c1, STANDING) + rng.normal(0, 2, (13, 2))
    uv2 = (project(c2, STANDING) + rng.normal(0, 2, (13, 2)))[left_right.MIRROR]  # swapped in view 2
    old, _ = _estimate(calib, uv1, uv2, lr_check=False)
    assert not old.ood and np.linalg.norm(old.joints - STANDING, axis=1).max() > 1.0  # the hole
    pose, est = _estimate(calib, uv1, uv2)
    assert pose.ood and pose.ood_reason == "lr_swap_suspected"
    assert np.linalg.norm(pose.joints - STANDING, axis=1).max() < 0.1  # triangulated with the swap undone
    assert est.counters.get("association.lr_anatomy") == 1
    clean, _ = _estimate(calib, uv1, uv2[left_right.MIRROR])
    assert not clean.ood and np.linalg.norm(clean.joints - STANDING, axis=1).max() < 0.1


def test_swap_on_the_shipped_rig_is_found_by_the_epipolar_test():
    calib = calibration(sim_rig(["cam0", "cam1"]))
    c1, c2 = calib.cameras
    X = STANDING + [1.3, -1.0, 0.0]
    rng = np.random.default_rng(5)
    uv1 = project(c1, X) + rng.normal(0, 2, (13, 2))
    uv2 = (project(c2, X) + rng.normal(0, 2, (13, 2)))[left_right.MIRROR]
    old, _ = _estimate(calib, uv1, uv2, lr_check=False)
    assert not old.ood and np.linalg.norm(old.joints - X, axis=1).max() > 0.3
    pose, est = _estimate(calib, uv1, uv2)
    assert pose.ood and pose.ood_reason == "lr_swap_suspected"
    assert np.linalg.norm(pose.joints - X, axis=1).max() < 0.1
    assert est.counters.get("association.lr_epipolar") == 1


def test_the_track_settles_what_views_and_anatomy_cannot():
    """Views that fit both labellings and two plausible skeletons: the track's last pose decides; without
    one the pair is ambiguous."""
    Xp = STANDING.copy()
    Xm = STANDING.copy()
    Xm[[5, 6], 1] += [0.3, -0.3]  # the wrists' depths exchanged: both torsos plausible
    C = np.tile(np.eye(3) * 0.03**2, (NUM_JOINTS, 1, 1))  # 3 cm std per axis
    sums = (10.0, 11.0, 12)  # chi-square(12) accepts both
    choose = left_right.choose_labelling
    assert choose(sums, Xp, C, Xm, None) == ("ambiguous", "none")
    ref = Xp + np.random.default_rng(0).normal(0, 0.03, Xp.shape)  # last pose, a few cm of motion since
    assert choose(sums, Xp, C, Xm, ref) == ("as_detected", "track")
    assert choose(sums, Xm, C, Xp, ref) == ("mirrored", "track")
    assert choose(sums, Xp, C, Xp + 0.05, None) == ("as_detected", "harmless")  # 5 cm: inside the 99 % ellipsoid
    assert choose(sums, Xp, C / 9, Xp + 0.05, None)[1] != "harmless"  # with 1 cm std it is not
    assert choose((10.0, 80.0, 12), Xp, C, Xm, None) == ("as_detected", "epipolar")
    assert choose((80.0, 10.0, 12), Xp, C, Xm, None) == ("mirrored", "epipolar")
    assert choose((80.0, 90.0, 12), Xp, C, Xm, None)[0] == "ambiguous"  # sigmas wrong


def test_ambiguous_pair_without_a_track_is_published_ood():
    calib = rig(distance=3.0, baseline=1.5)
    c1, c2 = calib.cameras
    X = STANDING.copy()
    X[:, 0] *= 0.25  # side-on-ish: narrow torso, so both labellings look anatomical
    X[[5, 6], 1] += [0.35, -0.35]
    uv1, uv2 = project(c1, X), project(c2, X)
    s = Pose2DSettings(cross_view="fixed")
    est = MultiPersonEstimator(calib, s, Counters())
    pairs, _, _ = est.associator.associate([_det(c1.cam, uv1)], [_det(c2.cam, uv2)])
    assert pairs[0].decided_by == "none" and pairs[0].ambiguous and not pairs[0].mirrored
    pose, _ = _estimate(calib, uv1, uv2, est=est)
    assert pose.ood and pose.ood_reason == "lr_ambiguous" and pose.joints is not None


def test_tracker_reference_is_the_last_valid_pose_and_goes_stale():
    tr = PersonTracker()
    tr.step(0.0, [Observation(np.median(STANDING, axis=0), STANDING)])
    assert np.allclose(tr.references(0.04, 0.2)[0], STANDING)
    assert np.isnan(tr.references(0.3, 0.2)).all()
    tr.step(0.04, [Observation(np.median(STANDING, axis=0), None)])  # an OOD pose: the reference stays
    assert np.allclose(tr.references(0.08, 0.2)[0], STANDING, atol=0.05)


def _scenario_run(lr_check: bool, swap_frames: range, frames: int = 150):
    cams = sim_rig(["cam0", "cam1"])
    calib = calibration(cams)
    s = Pose2DSettings(seed=3, ood_rate=0.0, lr_check=lr_check)
    est, det, scene = MultiPersonEstimator(calib, s, Counters()), SimulatedDetector(s, calib), build_scene("approach_reach", 3)
    t0 = time.time() - frames * DT
    out = []
    for k in range(frames):
        truths = tuple(scene_truth(h, "approach_reach", j, cams, k, t0 + k * DT) for h, j in scene.poses_at(k * DT).items())
        tick = StereoInput(truths[0].stamp, k, est.cams, truths=truths)
        dets = det.detect(tick)
        if k in swap_frames:
            dets["cam1"] = [mirrored(d) for d in dets["cam1"]]
        (pose,) = est.estimate(tick, dets, "simulated")
        err = np.inf if pose.joints is None else float(np.linalg.norm(pose.joints - truths[0].joints, axis=1).max())
        out.append((pose, err))
    return out


def test_a_swap_episode_mid_track_is_never_a_valid_wrong_pose_and_clean_frames_stay_valid():
    swap = range(60, 75)
    new = _scenario_run(True, swap)
    old = _scenario_run(False, swap)
    assert sum(not p.ood and e > 0.3 for p, e in (old[k] for k in swap)) >= 5  # the previous rule's hole
    for k in swap:
        pose, err = new[k]
        assert pose.ood, k
        assert "lr_swap_suspected" in pose.ood_reason and err < 0.3, (k, pose.ood_reason, err)  # found and undone
    clean = [new[k] for k in range(len(new)) if k not in swap]
    assert sum(p.ood for p, _ in clean) <= 2  # of 135 clean frames
    assert all(e < 0.3 for p, e in clean if not p.ood)
