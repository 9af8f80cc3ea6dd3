"""The whole embedded pipeline as real processes on a real router (what `make run` starts).

Checks over the wire: occupancy flows at the camera rate and decodes, shield commands flow; kill -9
of the motion process makes the shield command STOP within 200 ms; the launcher restarts it and the
pipeline resumes by itself; malformed / wrong-shaped / NaN / stale payloads on the pose3d and
occupancy keys are rejected and counted while everything keeps running."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from shared import keys
from shared.codec import _to_wire, decode, encode
from shared.inbox import Inbox
from shared.messages import Occupancy, ShieldCommand, ShieldStatus
from shared.metrics import Counters
from shared.zenoh_session import ZenohConfig, open_session
from tests.conftest import ROOT, free_port

STARTUP_S = 45.0


def find_pid(module: str, endpoint: str) -> int | None:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if module.encode() in cmd and endpoint.encode() in cmd:
            return int(d.name)
    return None


class Recorder:
    def __init__(self, session):
        self.c = Counters()
        self.lock = threading.Lock()
        self.commands: list[tuple[float, str, str]] = []
        self.occ_times: list[float] = []
        self.occ = Inbox(session, keys.ALL_OCCUPANCY, Occupancy, self.c, name="occupancy")
        self.status = Inbox(session, "hrc/shield/*/status", ShieldStatus, self.c, name="status")
        self._sub = session.declare_subscriber("hrc/shield/*/command", self._on_cmd)
        self._sub2 = session.declare_subscriber(keys.ALL_OCCUPANCY, self._on_occ)

    def _on_cmd(self, sample):
        try:
            m = decode(ShieldCommand, sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.commands.append((time.time(), m.state, m.reason))

    def _on_occ(self, sample):
        with self.lock:
            self.occ_times.append(time.monotonic())

    def wait(self, pred, timeout):
        deadline = time.time() + timeout
        while time.time() < deadline:
            if pred():
                return True
            time.sleep(0.01)
        return False


@pytest.fixture
def pipeline(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), HRC_INSTANCE="")
    env.pop("HRC_INSTANCE")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services", "--endpoint", ep, "--duration", "150", "--render", "",
         "--log-dir", str(tmp_path / "logs"), "--restart-delay-s", "0.5", "--status-every-s", "1"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    session = open_session(ZenohConfig(connect=[ep]))
    try:
        yield ep, session, proc, tmp_path / "logs"
    finally:
        session.close()
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        assert "all processes stopped" in out, out[-3000:]
        # no orphans
        time.sleep(0.5)
        for m in ("shared.router", "services.camera", "services.pose2d", "services.motion", "services.shield"):
            assert find_pid(m, ep) is None, f"orphan {m}"


def test_pipeline_end_to_end(pipeline):
    ep, session, proc, log_dir = pipeline
    rec = Recorder(session)
    assert rec.wait(lambda: len(rec.occ_times) > 50, STARTUP_S), "no occupancy flowing"

    # Rate over 5 s at the subscriber.
    n0, t0 = len(rec.occ_times), time.monotonic()
    time.sleep(5.0)
    rate = (len(rec.occ_times) - n0) / (time.monotonic() - t0)
    assert rate >= 23.0, f"occupancy at {rate:.1f} Hz"
    assert rec.commands and rec.status.latest()

    # kill -9 the motion process while the shield lets the robot move.
    assert rec.wait(lambda: rec.commands and rec.commands[-1][1] != "STOP", 40.0), "shield never released the robot"
    pid = find_pid("services.motion", ep)
    assert pid
    t_kill = time.time()
    os.kill(pid, signal.SIGKILL)
    assert rec.wait(lambda: any(t > t_kill and s == "STOP" for t, s, _ in rec.commands), 2.0)
    t_stop = min(t for t, s, _ in rec.commands if t > t_kill and s == "STOP")
    assert t_stop - t_kill < 0.2, f"STOP {1e3 * (t_stop - t_kill):.0f} ms after kill -9"

    # The launcher restarts motion; the pipeline resumes by itself.
    t_back = time.time()
    assert rec.wait(lambda: find_pid("services.motion", ep) not in (None, pid), 10.0)
    assert rec.wait(lambda: any(t > t_back + 1.0 and s != "STOP" for t, s, _ in rec.commands), 60.0), \
        "shield did not release the robot after motion came back"

    # Bad input on pose3d and occupancy keys: rejected and counted, nothing dies.
    bad_session = open_session(ZenohConfig(connect=[ep]))
    try:
        good = rec.occ.latest()[keys.occupancy("h0")].msg
        stale = good.model_copy(update={"stamp": time.time() - 30.0, "seq": good.seq + 1})
        nan = _to_wire(good)
        nan["centers"]["data"] = np.full(good.centers.shape, np.nan).tobytes()
        wrong = _to_wire(good)
        wrong["radii"] = _to_wire(np.zeros((3, 13)))
        payloads = [b"\x00garbage", msgpack.packb(nan), msgpack.packb(wrong), encode(stale)]
        for key in (keys.pose3d("h0"), keys.occupancy("h0")):
            pub = bad_session.declare_publisher(key)
            time.sleep(0.3)
            for p in payloads:
                pub.put(p)
                time.sleep(0.02)
        time.sleep(1.5)
    finally:
        bad_session.close()
    status = next(iter(rec.status.latest().values())).msg
    rejected = {k: v for k, v in status.counters.items() if k.startswith("rejected.")}
    for reason in ("malformed", "nonfinite", "shape", "stale"):
        assert any(reason in k for k in rejected), f"shield did not count {reason}: {status.counters}"
    n1 = len(rec.occ_times)
    time.sleep(1.0)
    assert len(rec.occ_times) - n1 > 15, "occupancy stopped after bad input"
    assert proc.poll() is None
