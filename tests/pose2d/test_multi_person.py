"""Several people: cross-view association, tracking with stable ids, missing/expiry, new ids, ghosts.

Oracle: the simulator truth. Each published valid pose is matched to the nearest true person (mean
joint distance); a track id must only ever match one person and each person only one id."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from services.camera.rig import calibration, sim_rig
from services.camera.simulation.scene import build_scene
from services.camera.simulation.truth import sim_truth as scene_truth
from services.pose2d.association import CrossViewAssociator, mirrored
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.pairing import TruthGrouper
from services.pose2d.simulated_detector import SimulatedDetector
from shared.messages import Calibration
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, camera, project, rig, sim_truth

DT = 0.04


def _run(calib: Calibration, frames_truths, settings: Pose2DSettings, est=None):
    """Feed ticks (list of SimTruth per tick) through detector + estimator; returns (poses per tick, est)."""
    est = est or MultiPersonEstimator(calib, settings, Counters())
    det = SimulatedDetector(settings, calib)
    out = []
    for truths in frames_truths:
        if not truths:
            out.append([])
            continue
        tick = StereoInput(truths[0].stamp, truths[0].seq, est.cams, truths=tuple(truths))
        out.append(est.estimate(tick, det.detect(tick), "simulated"))
    return out, est


def _match(poses, truths, max_err=0.3):
    """(track id, true human) for every valid pose within ``max_err`` m mean joint error of a person."""
    pairs = []
    for p in poses:
        if p.ood or p.joints is None:
            continue
        errs = {t.human: float(np.linalg.norm(p.joints - t.joints, axis=1).mean()) for t in truths}
        h = min(errs, key=errs.get)
        if errs[h] < max_err:
            pairs.append((p.human, h))
    return pairs


def _scenario_ticks(name: str, seed: int, frames: int):
    cams = sim_rig(["cam0", "cam1"])
    calib = calibration(cams, stamp=time.time())
    scene = build_scene(name, seed)
    t0 = time.time() - frames * DT
    ticks = [[scene_truth(h, name, j, cams, k, t0 + k * DT) for h, j in scene.poses_at(k * DT).items()]
             for k in range(frames)]
    return calib, ticks


def test_two_person_scenario_stable_ids_no_switches():
    calib, ticks = _scenario_ticks("two_person", 0, 375)  # 15 s: both people walk, reach, step back
    poses, est = _run(calib, ticks, Pose2DSettings(seed=5))
    ids_of: dict[str, set[str]] = {}
    humans_of: dict[str, set[str]] = {}
    matched = {"h0": 0, "h1": 0}
    switches, last = 0, {}
    for ps, ts in zip(poses, ticks):
        assert len({p.human for p in ps}) == len(ps)  # one pose per id per tick
        for tid, h in _match(ps, ts):
            ids_of.setdefault(h, set()).add(tid)
            humans_of.setdefault(tid, set()).add(h)
            matched[h] += 1
            switches += int(h in last and last[h] != tid)
            last[h] = tid
    assert switches == 0, (ids_of, humans_of)
    assert all(len(v) == 1 for v in ids_of.values()) and all(len(v) == 1 for v in humans_of.values())
    assert set(ids_of) == {"h0", "h1"} and len(est.tracker.tracks) == 2
    # ~5 % of frames carry a simulated OOD event (flagged, not matched); the rest are valid and matched
    assert min(matched.values()) > 0.8 * len(ticks), matched
    # every published pose belongs to a known track: no ghosts, no extra ids
    assert {p.human for ps in poses for p in ps} == set(humans_of)


def _two_people(calib, a_xy, b_xy, seq, stamp, drop_b=False):
    A = STANDING + np.array([a_xy[0], a_xy[1], 0.0])
    B = STANDING + np.array([b_xy[0], b_xy[1], 0.0])
    ts = [sim_truth(calib, A, seq, stamp, human="pa")]
    if not drop_b:
        ts.append(sim_truth(calib, B, seq, stamp, human="pb"))
    return ts


def test_missing_person_publishes_ood_until_expiry_then_a_new_id():
    calib = rig(distance=4.0, baseline=2.0)
    s = Pose2DSettings(ood_rate=0.0, track_expire_s=1.0)
    t0 = time.time() - 100
    gone = range(30, 70)  # 1.6 s away, longer than the 1.0 s expiry
    ticks = [_two_people(calib, (-0.9, 0.0), (0.9, 0.3), k, t0 + k * DT, drop_b=k in gone) for k in range(100)]
    poses, est = _run(calib, ticks, s)
    by_tick = [{p.human: p for p in ps} for ps in poses]
    ida = {tid for tid, h in _match(poses[0], ticks[0]) if h == "pa"}.pop()
    idb = {tid for tid, h in _match(poses[0], ticks[0]) if h == "pb"}.pop()
    assert all(ida in bt and not bt[ida].ood for bt in by_tick)  # A: same id, valid, throughout
    missing = [k for k in gone if idb in by_tick[k]]
    assert all(by_tick[k][idb].ood and by_tick[k][idb].ood_reason == "missing_person" and by_tick[k][idb].joints is None
               for k in missing)
    # published as missing for ~1.0 s (25 ticks) after the last sighting, then expired: no more poses
    assert 23 <= len(missing) <= 26 and missing == list(range(30, 30 + len(missing)))
    assert est.counters.get("tracking.expired") == 1
    new = {p.human for k in range(70, 100) for p in poses[k]} - {ida}
    assert len(new) == 1 and idb not in new  # B came back under a new id
    (idn,) = new
    assert all(idn in bt for bt in by_tick[71:])


def _nearest_errors(poses, ticks):
    """Per pose with joints: mean joint error (m) to the nearest true person of its tick."""
    return [min(float(np.linalg.norm(p.joints - t.joints, axis=1).mean()) for t in ts)
            for ps, ts in zip(poses, ticks) for p in ps if p.joints is not None]


def test_side_by_side_along_baseline_no_ghosts_thanks_to_tracks():
    """People translated along the baseline satisfy the epipolar constraint crosswise (ghost pairs);
    the tracks' predictions pick the right pairing. With the track term off, ghosts appear."""
    calib = rig(distance=4.0, baseline=2.0)
    s = Pose2DSettings(ood_rate=0.0, offset_std_m=0.0, offset_frame_std_m=0.0, alpha=0.2)
    t0 = time.time() - 100
    ticks = []
    for k in range(80):  # A and B start at different depths, then B walks into A's line (y = 0)
        yb = max(1.5 - 0.04 * k, 0.0)
        ticks.append(_two_people(calib, (-0.7, 0.0), (0.7, yb), k, t0 + k * DT))
    poses, est = _run(calib, ticks, s)
    errs = _nearest_errors(poses, ticks)
    assert max(errs) < 0.15, max(errs)  # noise only (a ghost is metres off)
    assert {p.human for ps in poses for p in ps} == {"h0", "h1"}
    # the same line-up without the tracks' help: the crosswise (ghost) pairing wins about half the time
    est_blind = MultiPersonEstimator(calib, s, Counters())
    est_blind.associator.track_weight = 0.0
    blind, _ = _run(calib, [ticks[k] for k in range(40, 80)], s, est_blind)
    assert max(_nearest_errors(blind, ticks[40:])) > 0.5


def test_lr_swap_in_one_view_is_paired_and_flagged():
    """Baseline vertical: a left/right swap moves joints across the epipolar lines. A swapped pair keeps
    its track but is OOD; as the first sighting it starts a track all the same and publishes OOD under it
    (a person seen in both views is there, even with a suspect pose)."""
    calib = Calibration(stamp=time.time(), cameras=[camera("low", (0.3, -3.0, 0.5)), camera("high", (0.0, -3.2, 2.2))])
    uv1, uv2 = project(calib.cameras[0], STANDING), project(calib.cameras[1], STANDING)
    from services.pose2d.simulated_detector import person_box
    from tests.pose2d.test_stereo_pose import _det

    good1, good2 = (replace(_det(c, uv), box=person_box(uv, np.ones(13, bool), 0.1)) for c, uv in (("low", uv1), ("high", uv2)))
    swapped2 = mirrored(good2)
    assoc = CrossViewAssociator(calib.cameras[0], calib.cameras[1])
    pairs, _, _ = assoc.associate([good1], [good2])
    assert len(pairs) == 1 and not pairs[0].mirrored
    pairs, _, _ = assoc.associate([good1], [swapped2])
    assert len(pairs) == 1 and pairs[0].mirrored
    est = MultiPersonEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    t = time.time()
    (first,) = est.estimate(StereoInput(t, 1, est.cams), {"low": [good1], "high": [good2]}, "test")
    assert not first.ood
    (pose,) = est.estimate(StereoInput(t + DT, 2, est.cams), {"low": [good1], "high": [swapped2]}, "test")
    assert pose.human == first.human and pose.ood and "lr_swap_suspected" in pose.ood_reason and pose.joints is not None
    assert np.abs(pose.joints - STANDING).max() < 0.05  # triangulated with the swap undone
    fresh = MultiPersonEstimator(calib, Pose2DSettings(cross_view="fixed"), Counters())
    (new,) = fresh.estimate(StereoInput(t, 1, est.cams), {"low": [good1], "high": [swapped2]}, "test")
    assert new.ood and "lr_swap_suspected" in new.ood_reason and new.human == "h0"
    assert fresh.counters.get("tracking.started") == 1 and fresh.counters.get("tracking.dropped") == 0
    (again,) = fresh.estimate(StereoInput(t + DT, 2, est.cams), {"low": [good1], "high": [good2]}, "test")
    assert again.human == "h0" and not again.ood  # the same id once its pose is valid


def test_truth_grouper_completes_ticks_and_learns_new_people():
    calib = rig()
    c = Counters()
    g = TruthGrouper(c, wait_s=0.02)
    t = time.time()
    a0, b0 = sim_truth(calib, STANDING, 0, t, "a"), sim_truth(calib, STANDING, 0, t, "b")
    assert g.add(a0, 0.0) == [[a0]]  # nobody known yet: the first message completes its tick
    assert g.add(b0, 0.001) == [] and c.get("grouping.late") == 1  # b is late once, then waited for
    a1, b1 = sim_truth(calib, STANDING, 1, t + DT, "a"), sim_truth(calib, STANDING, 1, t + DT, "b")
    assert g.add(a1, 0.04) == [] and g.add(b1, 0.041) == [[a1, b1]]
    a2 = sim_truth(calib, STANDING, 2, t + 2 * DT, "a")
    assert g.add(a2, 0.08) == [] and g.poll(0.09) is None and g.poll(0.101) == [a2]  # b gone: timeout
    a3 = sim_truth(calib, STANDING, 3, t + 3 * DT, "a")
    a4 = sim_truth(calib, STANDING, 4, t + 4 * DT, "a")
    assert g.add(a3, 0.12) == [] and g.add(a4, 0.16) == [[a3]]  # a newer seq completes the older tick


def test_truth_grouper_follows_a_restarted_camera():
    """A restarted camera counts seq from 0 while its stamps move on: not 'late', a new start."""
    calib = rig()
    c = Counters()
    g = TruthGrouper(c, wait_s=0.02)
    t = time.time() - 14.0
    for seq in range(200, 203):
        g.add(sim_truth(calib, STANDING, seq, t + seq * DT, "a"), seq * DT)
    late = sim_truth(calib, STANDING, 201, t + 201 * DT, "a")
    assert g.add(late, 9.0) == [] and c.get("grouping.late") == 1
    r0 = sim_truth(calib, STANDING, 0, t + 300 * DT, "a")
    assert g.add(r0, 12.0) == [[r0]]
    assert c.get("grouping.producer_restart") == 1 and c.get("grouping.late") == 1
    r1 = sim_truth(calib, STANDING, 1, t + 301 * DT, "a")
    assert g.add(r1, 12.04) == [[r1]]
