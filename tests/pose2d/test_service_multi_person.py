"""The real service with two simulated people over a real router: one pose3d stream per tracked id,
each id always the same person; when one person leaves, its id goes OOD (missing) and then silent."""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.messages import Pose3D, SimTruth
from tests.conftest import ROOT
from tests.pose2d.rig import STANDING, rig, sim_truth

DURATION_S = 11.0


def test_two_people_two_streams(router_endpoint, client_factory):
    calib = rig(distance=4.0, baseline=2.0)
    session = client_factory()
    queryable = session.declare_queryable(keys.CALIBRATION, lambda q: q.reply(keys.CALIBRATION, encode(calib)))
    poses: list[tuple[str, Pose3D]] = []
    lock = threading.Lock()

    def on_pose(sample):
        with lock:
            poses.append((str(sample.key_expr), decode(Pose3D, sample.payload.to_bytes())))

    sub = session.declare_subscriber(keys.ALL_POSE3D, on_pose)
    pubs = {h: session.declare_publisher(keys.sim_truth(h)) for h in ("pa", "pb")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.pose2d", "--zenoh-connect", router_endpoint, "--duration", str(DURATION_S),
         "--ood-rate", "0", "--cross-view", "fixed", "--track-expire-s", "0.6"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    truths: dict[tuple[int, str], SimTruth] = {}
    leave_seq = None
    first_seq = None
    try:
        t_end = time.monotonic() + DURATION_S - 1.0
        seq = 0
        while time.monotonic() < t_end and proc.poll() is None:
            with lock:
                started = len(poses) > 0
            if started and first_seq is None:
                first_seq = seq
            if first_seq is not None and leave_seq is None and seq >= first_seq + 50:
                leave_seq = seq  # 2 s after the service's first pose, person pb leaves the cell
            for h, x in (("pa", -0.9), ("pb", 0.9)):
                if h == "pb" and leave_seq is not None:
                    continue
                J = STANDING + np.array([x + 0.2 * np.sin(0.05 * seq), 0.3 * np.cos(0.05 * seq), 0.0])
                tr = sim_truth(calib, J, seq, human=h)
                truths[(seq, h)] = tr
                pubs[h].put(encode(tr))
            seq += 1
            time.sleep(0.04)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        sub.undeclare()
        queryable.undeclare()
        for p in pubs.values():
            p.undeclare()
    assert proc.returncode == 0, err[-3000:]
    assert leave_seq is not None and seq > leave_seq + 25, "the service started too late to see pb leave"
    counters = ast.literal_eval(re.findall(r"counters (\{.*\})", err)[-1])
    assert counters.get("tracking.started") == 2 and counters.get("tracking.expired") == 1, counters
    with lock:
        got = list(poses)
    assert all(k == keys.pose3d(p.human) for k, p in got)  # each id on its own key
    ids: dict[str, set[str]] = {}
    for _, p in got:
        if p.ood:
            continue
        errs = {h: np.linalg.norm(p.joints - truths[(p.seq, h)].joints, axis=1).mean()
                for h in ("pa", "pb") if (p.seq, h) in truths}
        h = min(errs, key=errs.get)
        assert errs[h] < 0.3
        ids.setdefault(p.human, set()).add(h)
    assert len(ids) == 2 and all(len(v) == 1 for v in ids.values()), ids  # two ids, no switch
    (id_b,) = [i for i, v in ids.items() if v == {"pb"}]
    after = [p for _, p in got if p.human == id_b and p.seq >= leave_seq]
    assert after and all(p.ood and p.ood_reason == "missing_person" for p in after)
    # published as missing for ~0.6 s (15 ticks), then silent
    assert 8 <= len(after) <= 20 and max(p.seq for p in after) < leave_seq + 20, len(after)
