"""An empty cell lets the robot run; someone coming in stops it; once they are gone it runs again (real
pose2d, motion and shield processes, real router). Before the roster the shield could not tell an empty
cell from a silent pipeline and stopped in both."""
from __future__ import annotations

import threading
import time

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.messages import Roster, ShieldCommand, ShieldStatus
from tests.integration.procs import MOTION_ISO, serve_calibration, start, stop
from tests.pose2d.rig import STANDING, rig, sim_truth

STARTUP_S = 40.0
NEAR = np.array([0.5, 0.3, 0.0])  # 0.58 m from the robot base (world origin)


def test_empty_cell_runs_person_stops_gone_runs_again(router_endpoint, client_factory):
    calib = rig(distance=4.0, baseline=2.0)
    session = client_factory()
    queryable = serve_calibration(session, calib)
    lock = threading.Lock()
    status: list[tuple[str, float, ShieldStatus]] = []
    rosters: list[tuple[str, Roster]] = []
    phase = ["empty"]

    def on_status(sample):
        with lock:
            status.append((phase[0], time.monotonic(), decode(ShieldStatus, sample.payload.to_bytes())))

    def on_roster(sample):
        with lock:
            rosters.append((str(sample.key_expr), decode(Roster, sample.payload.to_bytes())))

    subs = [session.declare_subscriber(keys.shield_status("panda"), on_status),
            session.declare_subscriber("hrc/roster/**", on_roster)]
    pub = session.declare_publisher(keys.sim_truth("p"))
    procs = [
        start("services.pose2d", router_endpoint, "--ood-rate", "0", "--cross-view", "fixed",
               "--track-expire-s", "0.5"),
        start("services.motion", router_endpoint, *MOTION_ISO, "--max-anchor-age-s", "0.4", "--track-expire-s", "1.0"),
        start("services.shield", router_endpoint),
    ]
    t_left = None
    try:
        seq, t_next = 0, None
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline and all(p.poll() is None for p in procs):
            now = time.monotonic()
            with lock:
                running = any(s.reason.startswith("cell_empty") for ph, _, s in status if ph == "empty")
            if phase[0] == "empty" and running and t_next is None:
                t_next = now + 1.0
            elif t_next is not None and now >= t_next:
                phase[0] = {"empty": "inside", "inside": "gone", "gone": "done"}[phase[0]]
                if phase[0] == "done":
                    break
                t_next = now + (2.0 if phase[0] == "inside" else 4.0)
                t_left = now if phase[0] == "gone" else t_left
            truth = sim_truth(calib, STANDING + NEAR, seq, human="p")
            if phase[0] != "inside":  # out of both views (behind the cameras' fields of view)
                truth = truth.model_copy(update={"in_view": np.zeros_like(truth.in_view)})
            pub.put(encode(truth))
            seq += 1
            time.sleep(0.04)
        alive = [p.poll() is None for p in procs]
    finally:
        errs = stop(procs, *subs, queryable, pub)
    assert all(alive), errs
    with lock:
        st, ro = list(status), list(rosters)
    assert phase[0] == "done", f"no CONTINUE in the empty cell: {[(s.state, s.reason) for _, _, s in st[-3:]]}"
    assert {k for k, _ in ro if k != keys.OCCUPANCY_ROSTER} and keys.OCCUPANCY_ROSTER in {k for k, _ in ro}
    inside = [s for ph, _, s in st if ph == "inside"][10:]  # past the first 0.4 s
    assert inside and all(s.state == "STOP" and len(s.humans) == 1 for s in inside), \
        [(s.state, s.reason) for s in inside[:5]]
    gone = [(t - t_left, s) for ph, t, s in st if ph == "gone"]
    running = [dt for dt, s in gone if s.reason.startswith("cell_empty")]
    # pose2d drops the track 0.5 s after the last sighting; motion deletes its key at the next roster (not
    # after its own 1.0 s expiry): the robot stays stopped that long, then runs
    assert running and 0.4 < running[0] < 1.5, running[:3]
    assert all(s.state == "STOP" for dt, s in gone if dt < running[0])
    after = [s.state for dt, s in gone if dt > running[0] + 0.3]
    # (a roster later than the shield's 80 ms watchdog on a busy host stops a cycle: safe, and rare)
    assert after and after.count("CONTINUE") >= 0.9 * len(after), after


def test_empty_cell_stops_within_200_ms_when_cameras_or_pose2d_go_silent(router_endpoint, client_factory):
    """Running on an empty-cell claim must end as fast as running on occupancy does (issue 2's 200 ms): the
    claim is per capture, so silence upstream is no claim."""
    calib = rig(distance=4.0, baseline=2.0)
    session = client_factory()
    queryable = serve_calibration(session, calib)
    lock = threading.Lock()
    cmds: list[tuple[float, ShieldCommand]] = []

    def on_cmd(sample):
        with lock:
            cmds.append((time.monotonic(), decode(ShieldCommand, sample.payload.to_bytes())))

    sub = session.declare_subscriber(keys.shield_command("panda"), on_cmd)
    pub = session.declare_publisher(keys.sim_truth("p"))
    procs = [start("services.pose2d", router_endpoint, "--ood-rate", "0", "--cross-view", "fixed"),
             start("services.motion", router_endpoint, *MOTION_ISO),
             start("services.shield", router_endpoint)]
    seq = 0

    def feed(seconds: float, until_empty: bool = False) -> bool:
        nonlocal seq
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            truth = sim_truth(calib, STANDING + NEAR, seq, human="p")
            pub.put(encode(truth.model_copy(update={"in_view": np.zeros_like(truth.in_view)})))
            seq += 1
            time.sleep(0.04)
            with lock:
                if until_empty and cmds and cmds[-1][1].reason.startswith("cell_empty"):
                    return True
        return False

    def first_stop_after(t0: float) -> float:
        with lock:
            return next(t for t, c in cmds if t > t0 and c.state == "STOP") - t0

    try:
        assert feed(40.0, until_empty=True), "never ran in the empty cell"
        feed(0.5)
        t_silent = time.monotonic()  # the cameras go silent (no truth, so no stereo tick and no roster)
        time.sleep(0.6)
        camera_stop = first_stop_after(t_silent)
        assert feed(5.0, until_empty=True), "did not resume once the cameras were back"
        feed(0.5)
        t_kill = time.monotonic()
        procs[0].kill()
        feed(0.6)
        pose2d_stop = first_stop_after(t_kill)
        with lock:
            after = [c.state for t, c in cmds if t > t_kill + pose2d_stop]
    finally:
        errs = stop(procs, sub, queryable, pub)
    print(f"STOP after cameras silent {camera_stop*1e3:.0f} ms, after pose2d killed {pose2d_stop*1e3:.0f} ms")
    assert camera_stop < 0.2 and pose2d_stop < 0.2, (camera_stop, pose2d_stop, errs[1:])
    assert after and set(after) == {"STOP"}  # and it stays stopped
