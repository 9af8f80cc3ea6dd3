"""A person who disappears: ISO-growing, then invalid sets, then a DELETE on its occupancy key once
``track_expire_s`` passed without any pose3d; a person still reported (OOD) keeps its key (real service
process, real router)."""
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
from shared.messages import Occupancy, Pose3D
from tests.motion.test_service_integration import ROOT

HUMAN = "gone"
JOINTS = np.linspace([0.0, 1.5, 0.1], [0.3, 1.8, 1.7], 13)


def _valid(seq: int) -> Pose3D:
    return Pose3D(seq=seq, stamp=time.time(), human=HUMAN, joints=JOINTS, covs=np.tile(1e-4 * np.eye(3), (13, 1, 1)),
                  ood=False, source="test")


def _ood(seq: int) -> Pose3D:
    return Pose3D(seq=seq, stamp=time.time(), human=HUMAN, ood=True, ood_reason="low_confidence", source="test")


def _expiry_run(router_endpoint, client_factory, ood_s: float):
    """Valid poses until the service answers, then ``ood_s`` of OOD poses, then silence for 4 s. Returns
    (occupancy events (t, 'put'|'delete', msg), time of the last valid pose, of the last pose, log)."""
    sess = client_factory()
    events: list[tuple[float, str, Occupancy | None]] = []
    lock = threading.Lock()

    def on_occ(sample):
        with lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                events.append((time.monotonic(), "delete", None))
            else:
                events.append((time.monotonic(), "put", decode(Occupancy, sample.payload.to_bytes())))

    sub = sess.declare_subscriber(keys.occupancy(HUMAN), on_occ)
    pub = sess.declare_publisher(keys.pose3d(HUMAN))
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.motion", "--zenoh-connect", router_endpoint,
         "--predictor", "constant_velocity", "--mode", "iso13855", "--slu", "",
         "--max-anchor-age-s", "0.4", "--track-expire-s", "1.2"],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        seq = 0
        while time.monotonic() < deadline:  # until the service answers, then 1 s more
            pub.put(encode(_valid(seq)))
            seq += 1
            time.sleep(0.04)
            with lock:
                puts = [e for e in events if e[1] == "put"]
            if len(puts) > 25:
                break
        t_valid = time.monotonic()
        assert any(e[1] == "put" for e in events)
        while time.monotonic() < t_valid + ood_s:
            pub.put(encode(_ood(seq)))
            seq += 1
            time.sleep(0.04)
        t_last = time.monotonic()
        while time.monotonic() < t_last + 4.0:
            time.sleep(0.05)
        with lock:
            ev = list(events)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=15)
        sub.undeclare()
    return ev, t_valid, t_last, out


def test_vanished_person_is_deleted_after_expiry(router_endpoint, client_factory):
    ev, _, t_last, out = _expiry_run(router_endpoint, client_factory, ood_s=0.0)
    deletes = [t for t, kind, _ in ev if kind == "delete"]
    assert deletes, "no DELETE after the person vanished"
    assert 1.0 < deletes[0] - t_last < 2.5
    before = [o for t, kind, o in ev if kind == "put" and t_last + 0.6 < t < deletes[0]]
    assert before and all(not o.valid.any() for o in before), "sets must be invalid before the DELETE"
    assert not [t for t, kind, _ in ev if kind == "put" and t > deletes[0] + 0.1]
    assert "expired" in out


def test_person_still_reported_ood_keeps_its_key(router_endpoint, client_factory):
    """3 s of OOD poses (longer than track_expire_s 1.2 s): invalid sets on the same key throughout, no
    DELETE until the poses stop (then the usual expiry)."""
    ev, t_valid, t_last, out = _expiry_run(router_endpoint, client_factory, ood_s=3.0)
    deletes = [t for t, kind, _ in ev if kind == "delete"]
    assert deletes and all(t > t_last for t in deletes), "deleted while pose2d still reported the person"
    assert 1.0 < deletes[0] - t_last < 2.5
    during = [o for t, kind, o in ev if kind == "put" and t_valid + 0.6 < t < t_last]
    assert len(during) > 50 and all(o.ood and not o.valid.any() for o in during)
