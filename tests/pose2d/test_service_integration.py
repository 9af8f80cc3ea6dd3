"""The real service as a subprocess on a real router: calibration queryable + SimTruth in, Pose3D out.

Checks over the wire: poses carry the truth's stamp/seq and source, valid poses agree with the truth
within a few covariance sigmas, OOD events arrive flagged, and malformed / NaN / wrong-shape / stale
truth messages do not crash the service and are counted by reason (from its exit log line)."""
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

DURATION_S = 9.0


def _bad_truths(calib, seq):
    good = sim_truth(calib, STANDING, seq)
    nan = good.model_copy(update={"joints": np.where(np.eye(13, 3, dtype=bool), np.nan, good.joints)})
    shape = good.model_copy(update={"joints2d": good.joints2d[:, :12]})
    stale = good.model_copy(update={"stamp": time.time() - 5.0, "seq": seq + 1})
    return [b"\xc1not msgpack", encode(nan), encode(shape), encode(stale)]


def test_service_over_the_wire(router_endpoint, client_factory):
    calib = rig(dist=(-0.05, 0.01, 0.0, 0.0, 0.0))
    session = client_factory()
    queryable = session.declare_queryable(keys.CALIBRATION, lambda q: q.reply(keys.CALIBRATION, encode(calib)))
    poses: list[Pose3D] = []
    lock = threading.Lock()

    def on_pose(sample):
        with lock:
            poses.append(decode(Pose3D, sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.pose3d("h0"), on_pose)
    truth_pub = session.declare_publisher(keys.sim_truth("h0"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.pose2d", "--zenoh-connect", router_endpoint, "--duration", str(DURATION_S),
         "--calibrate-frames", "20", "--ood-rate", "0.1", "--seed", "11"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    truths: dict[int, SimTruth] = {}
    try:
        t_end = time.monotonic() + DURATION_S - 1.0
        seq, injected = 0, False
        rng = np.random.default_rng(2)
        while time.monotonic() < t_end and proc.poll() is None:
            J = STANDING + np.array([0.3 * np.sin(0.2 * seq), 0.2 * np.cos(0.1 * seq), 0.0]) + rng.normal(0, 0.01, (13, 3))
            tr = sim_truth(calib, J, seq)
            truths[seq] = tr
            truth_pub.put(encode(tr))
            seq += 1
            with lock:
                started = bool(poses)
            if started and not injected:
                for _ in range(3):
                    for payload in _bad_truths(calib, seq):
                        truth_pub.put(payload)
                seq += 2
                injected = True
            time.sleep(0.04)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        sub.undeclare()
        queryable.undeclare()
        truth_pub.undeclare()
    assert proc.returncode == 0, err[-3000:]
    assert "SIMULATED 2D DETECTOR" in err and "cross-view calibration from 20 frames" in err
    counters = ast.literal_eval(re.findall(r"counters (\{.*\})", err)[-1])
    for reason in ("malformed", "nonfinite", "shape", "stale"):
        assert counters.get(f"rejected.{reason}", 0) >= 3, (reason, counters)

    with lock:
        got = list(poses)
    assert len(got) > 60 and counters["published.pose3d"] >= len(got)
    assert all(p.source == "simulated" and p.stamp == truths[p.seq].stamp for p in got)
    valid = [p for p in got if not p.ood]
    ood = [p for p in got if p.ood]
    assert ood and all(p.ood_reason for p in ood) and len(valid) > 0.7 * len(got)
    d = np.concatenate([np.sqrt(np.einsum("ji,jik,jk->j", p.joints - truths[p.seq].joints,
                                          np.linalg.inv(p.covs), p.joints - truths[p.seq].joints)) for p in valid])
    # Mahalanobis distances of a sound 3D covariance: chi(3) has median 1.54 and 99.9 % below 4.0
    assert np.median(d) < 2.5 and np.quantile(d, 0.99) < 5.0, (np.median(d), np.quantile(d, 0.99))
    assert re.search(r"triangulation ms p50/p99 [\d.]+/[\d.]+ over \d+ frames", err)
