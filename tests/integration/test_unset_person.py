"""A person pose2d reports but whose poses never become an occupancy stops the robot (real motion and shield
processes, real router; the test plays pose2d). Person a stands 3 m from the robot and is tracked: the robot
runs. Then pose2d's roster also names b, whose poses motion rejects as stale (a lagging link, a clock step):
motion has no set for b, and a shield deciding on the sets it has would run the robot on a alone. The
relayed roster names b, so the shield stops (reason ``unset``) until b's sets arrive or b leaves the roster."""
from __future__ import annotations

import threading

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.messages import Roster, ShieldStatus
from tests.integration.procs import MOTION_ISO, play_phases, start, stop, valid_pose

FAR = np.linspace([3.0, 0.0, 0.1], [3.3, 0.3, 1.7], 13)  # 3 m from the robot base (world origin)
STALE_S = 1.0  # older than motion's max_pose_age_s: rejected on arrival


def test_a_listed_person_without_sets_stops_the_robot(router_endpoint, client_factory):
    session = client_factory()
    lock = threading.Lock()
    status: list[tuple[str, ShieldStatus]] = []
    phase = ["a_only"]

    def on_status(sample):
        with lock:
            status.append((phase[0], decode(ShieldStatus, sample.payload.to_bytes())))

    sub = session.declare_subscriber(keys.shield_status("panda"), on_status)
    pubs = {h: session.declare_publisher(keys.pose3d(h)) for h in ("a", "b")}
    pub_roster = session.declare_publisher(keys.pose_roster("p1"))
    procs = [
        start("services.motion", router_endpoint, *MOTION_ISO),
        start("services.shield", router_endpoint),
    ]
    def running() -> bool:
        with lock:
            return any(s.state == "CONTINUE" for ph, s in status if ph == "a_only")

    def tick(ph: str, seq: int, stamp: float) -> None:
        humans = ["a"] if ph == "a_only" else ["a", "b"]
        pubs["a"].put(encode(valid_pose("a", seq, stamp, FAR)))
        if "b" in humans:
            pubs["b"].put(encode(valid_pose("b", seq, stamp - STALE_S, FAR)))
        pub_roster.put(encode(Roster(seq=seq, stamp=stamp, humans=humans, unaccounted=0, source="test")))

    try:
        play_phases(procs, phase, ("a_only", "b_unset", "done"), running, tick)
        alive = [p.poll() is None for p in procs]
    finally:
        errs = stop(procs, sub, pub_roster, *pubs.values())
    assert all(alive), errs
    assert phase[0] == "done", f"the robot never ran with a alone: {[(s.state, s.reason) for _, s in status[-3:]]}"
    with lock:
        st = list(status)
    unset = [s for ph, s in st if ph == "b_unset"][10:]  # past the first 0.4 s
    assert unset and all(s.state == "STOP" and s.reason.startswith("unset") for s in unset), \
        [(s.state, s.reason) for s in unset[:5]]
