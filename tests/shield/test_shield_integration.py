"""The shield as a real process on a real Zenoh router: far -> CONTINUE, near -> STOP, lost producer or
data -> STOP within 200 ms of the last message, resumes by itself, bad input counted and never CONTINUE."""
from __future__ import annotations

import collections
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
import zenoh

from shared import keys
from shared.codec import decode, encode
from shared.liveliness import declare_alive
from shared.messages import ShieldCommand, ShieldStatus
from shared.zenoh_session import safety_publisher
from tests.shield.factory import person_occupancy

ROOT = Path(__file__).resolve().parents[2]
FAR, NEAR = 3.0, 0.6
BOUND_S = 0.2  # issue 2: STOP within 200 ms of the last message


class Recorder:
    """Shield commands and statuses as they arrive (monotonic receive time)."""

    def __init__(self, session):
        self.cmds: list[tuple[float, ShieldCommand]] = []
        self.status: ShieldStatus | None = None
        self.occ_rx: float = 0.0
        self.lock = threading.Lock()
        self.subs = [
            session.declare_subscriber(keys.shield_command("panda"), self._cmd),
            session.declare_subscriber(keys.shield_status("panda"), self._status),
            session.declare_subscriber(keys.ALL_OCCUPANCY, self._occ),
        ]

    def _cmd(self, s):
        c = decode(ShieldCommand, s.payload.to_bytes())
        with self.lock:
            self.cmds.append((time.monotonic(), c))

    def _status(self, s):
        self.status = decode(ShieldStatus, s.payload.to_bytes())

    def _occ(self, s):
        self.occ_rx = time.monotonic()

    def since(self, t: float) -> list[tuple[float, ShieldCommand]]:
        with self.lock:
            return [(tr, c) for tr, c in self.cmds if tr >= t]

    def wait_state(self, state: str, after: float, timeout: float, reason: str | None = None) -> float:
        """Receive time of the first command with ``state`` (and reason prefix) after ``after``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for tr, c in self.since(after):
                if c.state == state and (reason is None or c.reason.startswith(reason)):
                    return tr
            time.sleep(0.005)
        last = self.since(after)[-3:]
        raise AssertionError(f"no {state} ({reason}) within {timeout} s; last: {[(c.state, c.reason) for _, c in last]}")


class Feeder:
    """Occupancy of one person at 25 Hz from a thread; ``x`` and ``on`` are switched by the test."""

    def __init__(self, session, human="h0"):
        self.pub = safety_publisher(session, keys.occupancy(human))
        self.human = human
        self.x = FAR
        self.on = threading.Event()
        self.quit = threading.Event()
        self.last_put = 0.0
        self.seq = 0
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while not self.quit.is_set():
            if self.on.is_set():
                self.pub.put(encode(person_occupancy(self.x, seq=self.seq, human=self.human)))
                self.last_put = time.monotonic()
                self.seq += 1
            time.sleep(0.04)

    def pause(self) -> float:
        """Stop publishing; returns the monotonic time of the last message sent."""
        self.on.clear()
        time.sleep(0.045)  # let an in-flight iteration finish
        return self.last_put


def bad_payloads() -> dict[str, bytes]:
    good = msgpack.unpackb(encode(person_occupancy(FAR, human="h1")), raw=False)
    nan = dict(good, centers=dict(good["centers"], data=np.full((11, 13, 3), np.nan).tobytes()))
    shape = dict(good, centers={"dtype": "<f8", "shape": [11, 12, 3], "data": np.zeros((11, 12, 3)).tobytes()})
    # a shape whose element count wraps round to 0 in int64 (once crashed the decoder instead of rejecting)
    wrap = dict(good, centers={"dtype": "<f8", "shape": [2**62, 4], "data": b""})
    return {
        "malformed": b"\xc1not msgpack",
        "malformed/wrapping shape": msgpack.packb(wrap, use_bin_type=True),
        "nonfinite": msgpack.packb(nan, use_bin_type=True),
        "shape": msgpack.packb(shape, use_bin_type=True),
        "stale": encode(person_occupancy(FAR, human="h1", stamp=time.time() - 1.0)),
        "key": encode(person_occupancy(FAR, human="h0")),  # h0's sets on h1's key: nobody's
    }


@pytest.fixture(params=["panda", "workspace"])
def shield(request, router_endpoint, tmp_path):
    log = open(tmp_path / "shield.log", "w")
    env = dict(os.environ, PYTHONPATH=str(ROOT), HRC_LOG_LEVEL="INFO", HRC_SHIELD_ROBOT_MODEL=request.param)
    proc = subprocess.Popen([sys.executable, "-m", "services.shield", "--zenoh-connect", router_endpoint],
                            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        sys.stderr.write((tmp_path / "shield.log").read_text()[-3000:])


def test_shield_over_the_wire(shield, client_factory, router_endpoint):
    session = client_factory()
    rec = Recorder(session)
    feed = Feeder(session)
    token = declare_alive(session, "motion", "test")
    try:
        feed.on.set()
        t = rec.wait_state("CONTINUE", 0.0, 15.0)  # includes the shield's start-up
        # near -> STOP (reason: sets reach the robot), far again -> CONTINUE
        feed.x = NEAR
        t = rec.wait_state("STOP", t, 1.0)
        assert rec.since(t)[0][1].reason.split(":")[0] in ("near", "braking", "unverified")
        feed.x = FAR
        t = rec.wait_state("CONTINUE", t, 1.0)
        time.sleep(0.2)  # let the near data in flight drain

        # producer gone (token undeclared) and data stops: STOP within 200 ms of the last message
        last = feed.pause()
        token.undeclare()
        t_undeclare = time.monotonic()
        t_stop = rec.wait_state("STOP", last, 1.0)
        assert t_stop - last < BOUND_S, f"STOP {t_stop - last:.3f} s after the last message"
        print(f"token lost + data stop: STOP {1e3 * (t_stop - last):.1f} ms after the last message, "
              f"{1e3 * (t_stop - t_undeclare):.1f} ms after the token was undeclared")
        assert all(c.state == "STOP" for _, c in rec.since(t_stop + 0.01)), (
            "STOP did not hold", [(round(tr - last, 4), c.state, c.reason) for tr, c in rec.since(last - 0.1)])
        token = declare_alive(session, "motion", "test")
        feed.on.set()
        t = rec.wait_state("CONTINUE", t_stop, 2.0)  # resumes by itself
        time.sleep(0.1)

        # hung producer (token alive, no data): the data watchdog gives STOP within 200 ms too
        last = feed.pause()
        t_stop = rec.wait_state("STOP", last, 1.0)
        assert t_stop - last < BOUND_S, f"watchdog STOP {t_stop - last:.3f} s after the last message"
        print(f"hung producer: STOP {1e3 * (t_stop - last):.1f} ms after the last message")
        feed.on.set()
        t = rec.wait_state("CONTINUE", t_stop, 2.0)

        # bad input on a second key: counted by reason, STOP ("rejected") while it is the news
        # reliable, blocking publisher: the test must not lose its own bad messages to DROP
        pub_bad = session.declare_publisher(keys.occupancy("h1"), congestion_control=zenoh.CongestionControl.BLOCK)
        t_bad = time.monotonic()
        for payload in bad_payloads().values():
            pub_bad.put(payload)
            time.sleep(0.005)
        t_rej = rec.wait_state("STOP", t_bad, 1.0, "rejected")
        hold_end = t_bad + 0.5  # reject_hold_s default
        window = [c for tr, c in rec.since(t_rej) if tr < hold_end - 0.05]
        assert window and all(c.state == "STOP" for c in window), "bad input must never give CONTINUE"
        t = rec.wait_state("CONTINUE", hold_end, 2.0)

        # a NaN message as the newest on the live key: the newest data is missing -> STOP "rejected"
        # (checked before the watchdog, so it is the reason even on a slow machine), then resume
        pub_h0 = session.declare_publisher(keys.occupancy("h0"), congestion_control=zenoh.CongestionControl.BLOCK)
        feed.pause()
        t_nan = time.monotonic()
        pub_h0.put(bad_payloads()["nonfinite"].replace(b"h1", b"h0"))
        rec.wait_state("STOP", t_nan, 1.0, "rejected")
        feed.on.set()
        t = rec.wait_state("CONTINUE", t_nan, 2.0)
        time.sleep(0.15)  # next status (25 Hz)
        st = rec.status
        assert st is not None and st.link_a.shape[1] == 3 and st.link_r.shape == (st.link_a.shape[0],)
        for reason, n in collections.Counter(name.split("/")[0] for name in bad_payloads()).items():
            assert st.counters.get(f"rejected.{reason}", 0) >= n, st.counters
        assert st.cycle_ms_p99 > 0 and st.sp_iso_m is not None and st.min_separation_m is not None
        assert shield.poll() is None, "shield must survive bad input"
    finally:
        feed.quit.set()
        feed.thread.join(1)
        token.undeclare()
        for s in rec.subs:
            s.undeclare()


@pytest.mark.parametrize("shield", ["panda"], indirect=True)
def test_kill9_of_producer_stops_within_200ms(shield, client_factory, router_endpoint):
    session = client_factory()
    rec = Recorder(session)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    feeder = subprocess.Popen([sys.executable, "-m", "tests.shield.feeder", router_endpoint, str(FAR)],
                              cwd=ROOT, env=env)
    try:
        rec.wait_state("CONTINUE", 0.0, 15.0)
        time.sleep(0.3)
        feeder.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        feeder.wait(5)
        last = rec.occ_rx
        t_stop = rec.wait_state("STOP", t_kill - 0.05, 1.0)
        assert t_stop - last < BOUND_S, f"STOP {t_stop - last:.3f} s after the last message"
        assert t_stop - t_kill < 0.1, f"liveliness loss took {t_stop - t_kill:.3f} s"
        print(f"kill -9: STOP {1e3 * (t_stop - t_kill):.1f} ms after the kill, {1e3 * (t_stop - last):.1f} ms after the last message")
        reasons = {c.reason.split(":")[0] for _, c in rec.since(t_stop)}
        assert "producer_lost" in reasons or "watchdog" in reasons
    finally:
        if feeder.poll() is None:
            feeder.kill()
            feeder.wait()
        for s in rec.subs:
            s.undeclare()
