"""Service processes of the integration tests: start one on the test's router, stop them all."""
from __future__ import annotations

import os
import subprocess
import sys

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
