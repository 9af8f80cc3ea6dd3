"""A shifted prediction is published for the tick's own capture time: when the ticks' stamps are not exactly
``dt`` apart (jitter, cameras at another rate than ``rate_hz``), its balls grow by v_max times the slip."""
from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from shared import keys
from shared.codec import decode
from shared.inbox import Received
from shared.messages import Occupancy, Pose3D
from tests.motion.test_service_integration import HUMAN, RATE, valid_pose


def run_stamps(tmp_path, client_factory, router_endpoint, ood_stamps):
    """Fill H on the 25 Hz grid, then send OOD poses at ``ood_stamps`` (s after the last valid one); the
    occupancy published for the last of them."""
    conformal = pytest.importorskip("services.motion.conformal")
    from services.motion.config import MotionSettings
    from services.motion.service import MotionService
    from shared.service import ServiceContext
    from shared.zenoh_session import ZenohConfig

    alpha = np.full((10, 13), 3.0)
    art = conformal.make_artefact(alpha, epsilon=0.01, calibrator="max_score", n_windows=500, n_sequences=5,
                                  dt_s=1 / RATE, data={"split": "test"}, protocol="unit-test",
                                  model_id="constant_velocity", model_sha256="0" * 64)
    settings = MotionSettings(k_in=10, n_req=3, predictor="constant_velocity", mode="conformal", slu="",
                              calibration_path=str(conformal.save_calibration(art, tmp_path / "cal.json")),
                              humans=["*"])
    ctx = ServiceContext("motion", "test", settings, ZenohConfig(connect=[router_endpoint]), client_factory(),
                         logging.getLogger("motion.test"), threading.Event())
    got: list[Occupancy] = []
    sess = client_factory()
    sub = sess.declare_subscriber(keys.occupancy(HUMAN), lambda s: got.append(decode(Occupancy, s.payload.to_bytes())))
    service = MotionService(ctx)
    time.sleep(0.3)
    t0 = time.time() - 2.0
    mono = time.monotonic()
    for seq in range(12):
        t = t0 + seq / RATE
        service.on_pose(Received(keys.pose3d(HUMAN), valid_pose(seq, t), time.time(), mono + seq / RATE))
    last = t0 + 11 / RATE
    for i, dt in enumerate(ood_stamps):
        msg = Pose3D(seq=100 + i, stamp=last + dt, human=HUMAN, ood=True, source="test")
        service.on_pose(Received(keys.pose3d(HUMAN), msg, time.time(), mono + 11 / RATE + dt))
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline and (not got or got[-1].stamp != last + ood_stamps[-1]):
        time.sleep(0.01)
    sub.undeclare()
    return got[-1], service


def test_a_late_stamp_grows_the_shifted_sets(tmp_path, client_factory, router_endpoint):
    on_grid, _ = run_stamps(tmp_path, client_factory, router_endpoint, [1 / RATE, 2 / RATE])
    late, service = run_stamps(tmp_path, client_factory, router_endpoint, [1 / RATE, 2.45 / RATE])  # 18 ms late
    assert on_grid.valid.all() and late.valid.all()
    grow = late.radii[1:-1] - on_grid.radii[1:-1]  # the steps still from M (the last is the ISO step)
    assert np.allclose(grow, late.v_max * 0.45 / RATE, atol=1e-9), grow
    assert np.allclose(late.centers[1:-1], on_grid.centers[1:-1])  # same slots, same centres


def test_cameras_faster_than_rate_hz_are_reported(tmp_path, client_factory, router_endpoint, caplog):
    """30 fps into a 25 Hz service: every interval rounds to one tick, so after 9 shifts the slots are 60 ms
    ahead of the times they are published for; the sets cover that and the service says why."""
    on_grid, service = run_stamps(tmp_path, client_factory, router_endpoint, [j / RATE for j in range(1, 10)])
    assert service.counters.get("timing.off_grid") == 0
    with caplog.at_level(logging.WARNING, logger="motion.test"):
        fast, service = run_stamps(tmp_path, client_factory, router_endpoint, [j / 30.0 for j in range(1, 10)])
    assert service.counters.get("timing.off_grid") >= 1
    assert "off the 25 Hz tick grid" in caplog.text
    # step 1 is M's last slot left after 9 shifts, the same prediction in both runs
    assert np.allclose(fast.centers[1], on_grid.centers[1])
    assert np.allclose(fast.radii[1] - on_grid.radii[1], fast.v_max * (9 / RATE - 9 / 30.0), atol=1e-9)
