"""A camera that cannot see stops the robot, whoever the other camera still tracks (real motion and shield
processes, real router; the test plays pose2d). Person a stands 3 m from the robot and the robot runs. Then
pose2d's roster says cam1 is blind (frozen): anyone only cam1 would show could be in the cell, so the
shield stops (reason ``blind_view``) through motion's relay, and runs again once cam1 sees."""
from __future__ import annotations

import threading
import time

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.messages import Roster, ShieldStatus
from tests.integration.procs import MOTION_ISO, play_phases, start, stop, valid_pose

FAR = np.linspace([3.0, 0.0, 0.1], [3.3, 0.3, 1.7], 13)  # 3 m from the robot base (world origin)


def test_a_blind_camera_stops_the_robot_until_it_sees_again(router_endpoint, client_factory):
    session = client_factory()
    lock = threading.Lock()
    status: list[tuple[str, float, ShieldStatus]] = []
    phase = ["seeing"]

    def on_status(sample):
        with lock:
            status.append((phase[0], time.monotonic(), decode(ShieldStatus, sample.payload.to_bytes())))

    sub = session.declare_subscriber(keys.shield_status("panda"), on_status)
    pub = session.declare_publisher(keys.pose3d("a"))
    pub_roster = session.declare_publisher(keys.pose_roster("p1"))
    procs = [start("services.motion", router_endpoint, *MOTION_ISO), start("services.shield", router_endpoint)]

    def running() -> bool:
        with lock:
            return any(s.state == "CONTINUE" for ph, _, s in status if ph == "seeing")

    def tick(ph: str, seq: int, stamp: float) -> None:
        pub.put(encode(valid_pose("a", seq, stamp, FAR)))
        pub_roster.put(encode(Roster(seq=seq, stamp=stamp, humans=["a"], unaccounted=0, source="test",
                                     blind_views={"cam1": "frozen"} if ph == "blind" else {})))

    try:
        t_phase = play_phases(procs, phase, ("seeing", "blind", "again", "done"), running, tick)
        alive = [p.poll() is None for p in procs]
    finally:
        errs = stop(procs, sub, pub_roster, pub)
    assert all(alive), errs
    assert phase[0] == "done", f"the robot never ran: {[(s.state, s.reason) for _, _, s in status[-3:]]}"
    with lock:
        st = list(status)
    blind = [s for ph, t, s in st if ph == "blind" and t > t_phase["blind"] + 0.4]
    assert blind and all(s.state == "STOP" and s.reason.startswith("blind_view") for s in blind), \
        [(s.state, s.reason) for s in blind[:5]]
    assert "cam1 (frozen)" in blind[0].reason
    again = [s.state for ph, t, s in st if ph == "again" and t > t_phase["again"] + 0.5]
    # (a roster later than the shield's 80 ms watchdog on a busy host stops a cycle: safe, and rare)
    assert again and again.count("CONTINUE") >= 0.9 * len(again), again
