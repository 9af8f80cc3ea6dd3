"""The motion service relays pose2d's roster with the keys it holds, and deletes a person's keys as soon as
a newer roster no longer lists them (real service process, real router)."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from shared import keys
from shared.codec import decode, encode
from shared.messages import Roster
from tests.conftest import ROOT
from tests.integration.procs import MOTION_ISO, valid_pose

JOINTS = np.linspace([0.0, 1.5, 0.1], [0.3, 1.8, 1.7], 13)


def test_relay_and_prompt_delete_of_a_person_pose2d_dropped(router_endpoint, client_factory):
    sess = client_factory()
    lock = threading.Lock()
    events: list[tuple[float, str, str]] = []  # (t, kind, key)
    relayed: list[tuple[float, Roster]] = []

    def on_occ(sample):
        with lock:
            events.append((time.monotonic(), "delete" if sample.kind == zenoh.SampleKind.DELETE else "put",
                           str(sample.key_expr)))

    def on_roster(sample):
        with lock:
            relayed.append((time.monotonic(), decode(Roster, sample.payload.to_bytes())))

    subs = [sess.declare_subscriber(keys.ALL_OCCUPANCY, on_occ),
            sess.declare_subscriber(keys.OCCUPANCY_ROSTER, on_roster)]
    pubs = {h: sess.declare_publisher(keys.pose3d(h)) for h in ("a", "b")}
    pub_roster = sess.declare_publisher(keys.pose_roster("p1"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.motion", "--zenoh-connect", router_endpoint,
         *MOTION_ISO, "--track-expire-s", "3.0"],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    t_drop = None
    try:
        seq, deadline = 0, time.monotonic() + 30
        while time.monotonic() < deadline:
            now, stamp = time.monotonic(), time.time()
            with lock:
                both = {k for _, kind, k in events if kind == "put"} >= {keys.occupancy("a"), keys.occupancy("b")}
            if both and t_drop is None:
                t_drop = now + 1.0
            humans = ["a", "b"] if t_drop is None or now < t_drop else ["a"]
            for h in humans:
                pubs[h].put(encode(valid_pose(h, seq, stamp, JOINTS)))
            pub_roster.put(encode(Roster(seq=seq, stamp=stamp, humans=humans, unaccounted=0, source="test")))
            seq += 1
            if t_drop is not None and now > t_drop + 1.5:
                break
            time.sleep(0.04)
        with lock:
            ev, rel = list(events), list(relayed)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        for s in subs:
            s.undeclare()
    assert t_drop is not None, out[-3000:]
    deletes = [t for t, kind, k in ev if kind == "delete" and k == keys.occupancy("b")]
    assert deletes and 0.0 < deletes[0] - t_drop < 0.3, (deletes, t_drop)  # not motion's own 3 s expiry
    assert not any(kind == "delete" and k == keys.occupancy("a") for _, kind, k in ev)
    before = [r for t, r in rel if t < t_drop - 0.2]
    after = [r for t, r in rel if t > deletes[0] + 0.1]
    assert before and all(r.humans == ["a", "b"] for r in before[5:])
    assert after and all(r.humans == ["a"] for r in after)
    assert "human b left: not in pose2d's roster" in out


def test_rosters_of_two_pose2d_instances_are_not_relayed(router_endpoint, client_factory):
    """Each instance's roster covers only its own people: relaying either would delete the other's people
    and could tell the shield an occupied cell is empty. Once one instance is alone again, relaying resumes."""
    sess = client_factory()
    lock = threading.Lock()
    relayed: list[tuple[float, Roster]] = []

    def on_roster(sample):
        with lock:
            relayed.append((time.monotonic(), decode(Roster, sample.payload.to_bytes())))

    sub = sess.declare_subscriber(keys.OCCUPANCY_ROSTER, on_roster)
    pubs = {p: sess.declare_publisher(keys.pose_roster(p)) for p in ("p1", "p2")}
    pose_pub = sess.declare_publisher(keys.pose3d("b"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.motion", "--zenoh-connect", router_endpoint, *MOTION_ISO],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    try:
        seq, t_alone, deadline = 0, None, time.monotonic() + 30
        while time.monotonic() < deadline:
            now, stamp = time.monotonic(), time.time()
            with lock:
                started = bool(relayed)
            if t_alone is None and started:  # the service relays p1 alone; now p2 (tracking b) joins for 2 s
                t_both = now
                t_alone = now + 2.0
            pose_pub.put(encode(valid_pose("b", seq, stamp, JOINTS)))
            pubs["p1"].put(encode(Roster(seq=seq, stamp=stamp, humans=[], unaccounted=0, source="test")))
            if t_alone is not None and now < t_alone:
                pubs["p2"].put(encode(Roster(seq=seq, stamp=stamp, humans=["b"], unaccounted=0, source="test")))
            seq += 1
            if t_alone is not None and now > t_alone + 2.0:
                break
            time.sleep(0.04)
        with lock:
            rel = list(relayed)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        sub.undeclare()
    assert t_alone is not None, out[-3000:]
    during = [r for t, r in rel if t_both + 0.1 < t < t_alone]
    assert not during, [r.humans for r in during][:5]  # nothing relayed while both publish
    resumed = [t for t, r in rel if t > t_alone]
    assert resumed and t_alone + 0.9 < resumed[0] < t_alone + 1.5, (resumed[:1], t_alone)
    assert "rosters from several pose2d instances ['p1', 'p2']" in out
