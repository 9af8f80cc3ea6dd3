"""Service processes of the integration tests: start one on the test's router, stop them all."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from shared import keys
from shared.codec import encode
from shared.messages import Pose3D
from tests.conftest import ROOT

# motion with ISO 13855 sets from a constant-velocity predictor and SLU off: no model to load, fast to start
MOTION_ISO = ("--predictor", "constant_velocity", "--mode", "iso13855", "--slu", "")


def start(module: str, endpoint: str, *args: str) -> subprocess.Popen:
    """``python -m <module>`` connected to ``endpoint``; stderr (its log) kept for the failure message."""
    return subprocess.Popen([sys.executable, "-m", module, "--zenoh-connect", endpoint, *args], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def stop(procs: list[subprocess.Popen], *declared: object) -> list[str]:
    """Terminate the processes (their logs' tails are returned) and undeclare the test's Zenoh entities."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    errs = [p.communicate(timeout=15)[1][-2000:] for p in procs]
    for d in declared:
        d.undeclare()  # type: ignore[attr-defined]
    return errs


def serve_calibration(session, calib):  # type: ignore[no-untyped-def]
    """The camera service's calibration queryable, answered by the test."""
    return session.declare_queryable(keys.CALIBRATION, lambda q: q.reply(keys.CALIBRATION, encode(calib)))


def valid_pose(human: str, seq: int, stamp: float, joints: np.ndarray) -> Pose3D:
    """A valid pose3d as pose2d publishes it (1 cm std per axis), for tests that play pose2d."""
    return Pose3D(seq=seq, stamp=stamp, human=human, joints=joints, covs=np.tile(1e-4 * np.eye(3), (len(joints), 1, 1)),
                  ood=False, source="test")


def play_phases(procs: list[subprocess.Popen], phase: list[str], order: tuple[str, ...],
                running: Callable[[], bool], tick: Callable[[str, int, float], None], hold_s: float = 2.0,
                startup_s: float = 40.0) -> dict[str, float]:
    """Play the test's side of the pipeline at 25 Hz: ``tick(phase, seq, capture stamp)`` every 40 ms while the
    processes live. ``phase[0]`` (read by the test's callbacks) starts as ``order[0]``, which lasts until
    ``running()`` first holds and 1 s more; each later phase lasts ``hold_s``; the last name in ``order`` ends
    the play. Returns each phase's start (monotonic); ``phase[0]`` is the last one reached."""
    started: dict[str, float] = {order[0]: time.monotonic()}
    seq, t_next = 0, None
    deadline = time.monotonic() + startup_s
    while time.monotonic() < deadline and all(p.poll() is None for p in procs):
        now = time.monotonic()
        if phase[0] == order[0] and t_next is None and running():
            t_next = now + 1.0
        elif t_next is not None and now >= t_next:
            phase[0] = order[order.index(phase[0]) + 1]
            started[phase[0]], t_next = now, now + hold_s
            if phase[0] == order[-1]:
                break
        tick(phase[0], seq, time.time())
        seq += 1
        time.sleep(0.04)
    return started
