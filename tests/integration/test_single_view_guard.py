"""A person only one camera sees stops the robot (real pose2d, motion and shield processes, real router).

Person A stands 3 m from the robot, seen by both cameras: the shield lets the robot run. Person B walks up
to 1 m from the robot seen by the left camera only (the right view masked, as an occlusion would): one
view cannot triangulate, so before the guard the shield decided on A alone and never heard of B. Now
pose2d gives B a provisional id publishing OOD ``single_view``, the shield stops, and once both views see
B the triangulated pose keeps that id (no second id, no gap on B's keys)."""
from __future__ import annotations

import threading
import time

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.messages import Pose3D, ShieldStatus
from tests.integration.procs import MOTION_ISO, serve_calibration, start, stop
from tests.pose2d.rig import STANDING, rig, sim_truth

STARTUP_S = 40.0
A_AT = np.array([0.0, 3.0, 0.0])
B_AT = np.array([0.9, 0.3, 0.0])  # 0.95 m from the robot base (world origin)


def test_one_view_person_stops_the_robot_then_keeps_its_id(router_endpoint, client_factory):
    calib = rig(distance=4.0, baseline=2.0)
    session = client_factory()
    queryable = serve_calibration(session, calib)
    lock = threading.Lock()
    poses: list[Pose3D] = []
    status: list[tuple[str, ShieldStatus]] = []
    phase = ["a_only"]

    def on_pose(sample):
        with lock:
            poses.append(decode(Pose3D, sample.payload.to_bytes()))

    def on_status(sample):
        with lock:
            status.append((phase[0], decode(ShieldStatus, sample.payload.to_bytes())))

    subs = [session.declare_subscriber(keys.ALL_POSE3D, on_pose),
            session.declare_subscriber(keys.shield_status("panda"), on_status)]
    pubs = {h: session.declare_publisher(keys.sim_truth(h)) for h in ("pa", "pb")}
    procs = [
        start("services.pose2d", router_endpoint, "--ood-rate", "0", "--cross-view", "fixed"),
        start("services.motion", router_endpoint, *MOTION_ISO),
        start("services.shield", router_endpoint),
    ]
    try:
        seq, t_phase = 0, None
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline and all(p.poll() is None for p in procs):
            with lock:
                running = any(s.state != "STOP" for ph, s in status if ph == "a_only")
            now = time.monotonic()
            if phase[0] == "a_only" and running and t_phase is None:
                t_phase = now + 1.0  # A alone lets the robot run: 1 s more, then B comes in
            elif t_phase is not None and now >= t_phase:
                phase[0] = {"a_only": "b_one_view", "b_one_view": "b_both", "b_both": "done"}[phase[0]]
                if phase[0] == "done":
                    break
                t_phase = now + 2.0
            truths = [sim_truth(calib, STANDING + A_AT, seq, human="pa")]
            if phase[0] in ("b_one_view", "b_both"):
                b = sim_truth(calib, STANDING + B_AT, seq, human="pb")
                if phase[0] == "b_one_view":
                    b = b.model_copy(update={"in_view": np.stack([b.in_view[0], np.zeros_like(b.in_view[1])])})
                truths.append(b)
            for t in truths:
                pubs[t.human].put(encode(t))
            seq += 1
            time.sleep(0.04)
        alive = [p.poll() is None for p in procs]
    finally:
        errs = stop(procs, *subs, queryable, *pubs.values())
    assert all(alive), errs
    assert phase[0] == "done", f"the pipeline did not let the robot run with A alone: {status[-3:]}"
    with lock:
        got, st = list(poses), list(status)
    ids_a = {p.human for p in got if p.joints is not None and np.linalg.norm(p.joints[0, :2] - A_AT[:2]) < 0.3}
    (id_a,) = ids_a
    b_poses = [p for p in got if p.human != id_a and p.seq < seq]  # (after the last truth both go missing)
    (id_b,) = {p.human for p in b_poses}  # one id for B, from its first one-view frame to the end
    one_view = [s for ph, s in st if ph == "b_one_view"][10:]  # past the first 0.4 s of the phase
    assert one_view and all(s.state == "STOP" and id_b in s.humans for s in one_view), \
        [(s.state, s.reason, s.humans) for s in one_view[:5]]
    first_valid = next(i for i, p in enumerate(b_poses) if not p.ood)
    assert first_valid >= 25 and all(p.ood_reason == "single_view" for p in b_poses[:first_valid])
    later = [p.ood_reason for p in b_poses[first_valid:] if p.ood]
    assert not later, later  # then triangulated, valid, same id
