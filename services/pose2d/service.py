"""Wiring of the pose2d service: calibration from the queryable, inputs via an Inbox, pose3d out.

Sim backend: subscribes to the simulator truth (``hrc/sim/*/truth``), one tick per truth message, and
publishes ``hrc/pose/<human>/pose3d`` with the truth's capture stamp and seq. (Image backends will pair
the two cameras' frames by stamp/seq instead; issue 6.)"""
from __future__ import annotations

import logging
import threading
import time

import zenoh

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import Detector2D, StereoInput
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.stereo_pose import StereoPoseEstimator
from shared import keys
from shared.codec import decode, encode
from shared.errors import WireError
from shared.inbox import Inbox
from shared.messages import Calibration, Pose3D, SimTruth
from shared.metrics import Counters
from shared.service import ServiceContext
from shared.zenoh_session import safety_publisher

# Enough to ride out a scheduling hiccup of a few frames at 25 Hz without growing latency unboundedly.
INPUT_QUEUE = 8
ERROR_LOG_EVERY_S = 5.0


def fetch_calibration(session: zenoh.Session, settings: Pose2DSettings, stop: threading.Event,
                      counters: Counters, log: logging.Logger) -> Calibration | None:
    """Query the calibration until a valid one arrives (start order does not matter).

    Returns None when stopped first; raises after ``calibration_timeout_s`` (0: never)."""
    t0 = time.monotonic()
    last_log = -1e9
    while not stop.is_set():
        for reply in session.get(keys.CALIBRATION, timeout=settings.calibration_retry_s):
            if reply.ok is None:
                counters.inc("calibration.error_reply")
                continue
            try:
                calib = decode(Calibration, reply.ok.payload.to_bytes())
            except WireError as err:
                counters.reject(err.reason, keys.CALIBRATION, err.detail, log)
                continue
            log.info("calibration received after %.1f s: cameras %s", time.monotonic() - t0,
                     [c.cam for c in calib.cameras])
            return calib
        waited = time.monotonic() - t0
        if settings.calibration_timeout_s and waited > settings.calibration_timeout_s:
            raise RuntimeError(f"no calibration on {keys.CALIBRATION} after {waited:.0f} s: is the camera service running?")
        if waited - last_log >= 5.0:
            log.info("waiting for the calibration on %s (%.0f s so far)", keys.CALIBRATION, waited)
            last_log = waited
        stop.wait(0.2)
    return None


def make_detector(settings: Pose2DSettings, calib: Calibration, log: logging.Logger) -> Detector2D:
    if settings.backend == "sim":
        return SimulatedDetector(settings, calib, log)
    raise ValueError(f"backend {settings.backend!r} not available")


class Pose2DNode:
    """Per-tick work, independent of where inputs come from (so tests and replays can drive it)."""

    def __init__(self, session: zenoh.Session, settings: Pose2DSettings, calib: Calibration,
                 counters: Counters, log: logging.Logger) -> None:
        self.session, self.s, self.counters, self.log = session, settings, counters, log
        self.detector = make_detector(settings, calib, log)
        self.estimator = StereoPoseEstimator(calib, settings, counters, log)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._last_error_log = -1e9
        log.info("triangulating from cameras %s", list(self.estimator.cams))

    def _publisher(self, human: str) -> zenoh.Publisher:
        pub = self._pubs.get(human)
        if pub is None:
            pub = self._pubs[human] = safety_publisher(self.session, keys.pose3d(human))
        return pub

    def on_truth(self, truth: SimTruth) -> Pose3D:
        tick = StereoInput(stamp=truth.stamp, seq=truth.seq, cams=self.estimator.cams, truth=truth)
        try:
            pose = self.estimator.estimate(tick, self.detector.detect(tick), truth.human, self.detector.source)
        except Exception as exc:  # a bug or an input the detector cannot handle: OOD, never a crash
            self.counters.inc("tick_error")
            now = time.monotonic()
            if now - self._last_error_log >= ERROR_LOG_EVERY_S:  # a persistent fault must not flood the log
                self._last_error_log = now
                self.log.exception("tick seq=%d failed (%d so far): %s", truth.seq, self.counters.get("tick_error"), exc)
            pose = Pose3D(seq=truth.seq, stamp=truth.stamp, human=truth.human, ood=True,
                          ood_reason="internal_error", source=self.detector.source)
        self._publisher(truth.human).put(encode(pose))
        self.counters.inc("published.pose3d")
        if pose.ood:
            self.counters.inc("published.pose3d_ood")
        return pose

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


def run(ctx: ServiceContext[Pose2DSettings]) -> None:
    s, log = ctx.settings, ctx.log
    calib = fetch_calibration(ctx.session, s, ctx.stop, ctx.counters, log)
    if calib is None:
        return
    node = Pose2DNode(ctx.session, s, calib, ctx.counters, log)
    inbox = Inbox(ctx.session, keys.ALL_SIM_TRUTH, SimTruth, ctx.counters, max_age_s=s.stale_s,
                  queue=INPUT_QUEUE, name="truth", logger=log)
    last_log = time.monotonic()
    try:
        while not ctx.stop.is_set():
            rec = inbox.get(timeout=0.1)
            if rec is not None:
                node.on_truth(rec.msg)
            if time.monotonic() - last_log >= s.log_every_s:
                last_log = time.monotonic()
                log.info("triangulation ms p50/p99 %.3f/%.3f; counters %s", *node.estimator.triangulation_ms(),
                         ctx.counters.snapshot())
    finally:
        p50, p99 = node.estimator.triangulation_ms()
        log.info("triangulation ms p50/p99 %.3f/%.3f over %d frames", p50, p99, len(node.estimator.tri_s))
        inbox.undeclare()
        node.close()
