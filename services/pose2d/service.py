"""Wiring of the pose2d service: calibration from the queryable, inputs via an Inbox, pose3d out.

Sim backend: subscribes to the simulator truth (``hrc/sim/*/truth``); the per-person messages of one
tick (same seq) are grouped (pairing.TruthGrouper) into one stereo tick. With ``multi_person`` (default)
every tracked person gets ``hrc/pose/<track id>/pose3d`` (multi_person.py); without, the best person per
view is published under the truth's human id. Capture stamp and seq are the truth's.
Image backends (YOLO) pair the two cameras' frames by seq/stamp (pairing.StereoPairer) instead."""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import zenoh

from services.pose2d.config import Pose2DSettings
from services.pose2d.cross_view import CrossViewModel
from services.pose2d.detector import Detection2D, Detector2D, StereoInput, vetted_views
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.pairing import TruthGrouper
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.stereo_pose import StereoPoseEstimator
from services.pose2d.uncertainty import UncertaintyModel, load_uncertainty
from shared import keys
from shared.codec import decode, encode
from shared.errors import WireError
from shared.inbox import Inbox
from shared.messages import Calibration, Pose3D, Roster, SimTruth
from shared.metrics import Counters
from shared.service import ServiceContext
from shared.zenoh_session import safety_publisher

# Enough to ride out a scheduling hiccup of a few frames at 25 Hz without growing latency unboundedly.
INPUT_QUEUE = 8
ERROR_LOG_EVERY_S = 5.0
VIEW_LINES_PER_WINDOW = 4  # blind / sees-again lines per camera per ERROR_LOG_EVERY_S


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
    if settings.backend == "yolo":
        from services.pose2d.yolo_detector import YoloPoseDetector  # optional extra: torch + ultralytics

        det = YoloPoseDetector(settings.weights, device=settings.device, imgsz=settings.imgsz, conf=settings.conf,
                               iou=settings.iou, nms_free=settings.nms_free, max_det=settings.max_det, logger=log)
        if settings.slu_2d_basis:  # SLU_2D: score every detection, flag a view above the calibrated tau
            from services.pose2d.slu_2d import Slu2dScorer

            scorer = Slu2dScorer.load(det.model, settings.slu_2d_basis, imgsz=settings.imgsz,
                                      nms_free=settings.nms_free, weights=settings.weights)
            det.set_ood_scorer(scorer, scorer.tau.tau)  # load() refuses a basis without its tau
        return det
    raise ValueError(f"backend {settings.backend!r} not available")


def initial_uncertainty(settings: Pose2DSettings, source: str, log: logging.Logger) -> CrossViewModel | UncertaintyModel:
    """The cross-view model triangulation starts with: the artefact (checked against the backend), or
    the fixed correlations. Online calibration (``calibrate``) starts from the artefact when one exists for
    this backend, because until its ``calibrate_frames`` frames are in, the raw detector sigma would make
    valid poses over-confident (3D coverage ~79 % instead of ~94 % on the simulator, docs/pose2d.md)."""
    fixed = CrossViewModel.fixed(settings.cross_corr_u, settings.cross_corr_v)
    if settings.cross_view == "fixed":
        return fixed
    path = Path(settings.uncertainty_path)
    online = settings.cross_view == "calibrate"
    if not online:  # 'artefact': a missing or malformed file, or one for another detector, is an error
        model = load_uncertainty(path)
        if model.detector_source != source:
            raise ValueError(f"uncertainty artefact {path} was calibrated for detector "
                             f"{model.detector_source!r}, the backend is {source!r}: calibrate this detector")
    else:  # 'calibrate' starts from the artefact when one fits this backend
        loaded = load_uncertainty(path) if path.is_file() else None
        if loaded is None or loaded.detector_source != source:
            log.warning("cross-view calibration: no uncertainty artefact for detector %r at %s, so the first %d "
                        "frames use the raw detector sigma", source, path, settings.calibrate_frames)
            return fixed
        model = loaded
    log.info("uncertainty artefact %s (%s): sigma scale %s%s", path, model.description, model.summary(),
             f"; online calibration replaces it after {settings.calibrate_frames} frames" if online else "")
    return model


class Pose2DNode:
    """Per-tick work, independent of where inputs come from (so tests and replays can drive it)."""

    def __init__(self, session: zenoh.Session, settings: Pose2DSettings, calib: Calibration,
                 counters: Counters, log: logging.Logger, instance: str = "pose2d") -> None:
        self.session, self.s, self.counters, self.log = session, settings, counters, log
        self.detector = make_detector(settings, calib, log)
        self.multi = MultiPersonEstimator(calib, settings, counters, log) if settings.multi_person else None
        self.estimator = self.multi.stereo if self.multi else StereoPoseEstimator(calib, settings, counters, log)
        self.estimator.model = initial_uncertainty(settings, self.detector.source, log)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._pub_roster = safety_publisher(session, keys.pose_roster(instance)) if self.multi else None
        self._roster_seq = 0
        self._blind: dict[str, str] = {}  # the last tick's blind views (logged when that changes)
        self._view_lines: dict[str, list[float]] = {}  # cam -> monotonic times of its recent blind/sees lines
        self._unlogged: dict[str, int] = {}  # cam -> changes not logged since its last line
        self._last_error_log = -1e9
        log.info("triangulating from cameras %s", list(self.estimator.cams))

    def _publisher(self, human: str) -> zenoh.Publisher:
        pub = self._pubs.get(human)
        if pub is None:
            pub = self._pubs[human] = safety_publisher(self.session, keys.pose3d(human))
        return pub

    def _failed(self, exc: Exception, seq: int) -> None:
        self.counters.inc("tick_error")
        now = time.monotonic()
        if now - self._last_error_log >= ERROR_LOG_EVERY_S:  # a persistent fault must not flood the log
            self._last_error_log = now
            self.log.exception("tick seq=%d failed (%d so far): %s", seq, self.counters.get("tick_error"), exc)

    def _publish(self, pose: Pose3D) -> None:
        self._publisher(pose.human).put(encode(pose))
        self.counters.inc("published.pose3d")
        if pose.ood:
            self.counters.inc("published.pose3d_ood")

    def on_tick(self, tick: StereoInput) -> list[Pose3D]:
        """Several people: detect, associate, triangulate, track; publish one pose per live track, then
        the tick's Roster. A failing tick publishes OOD for every live track (they must not go
        silent-valid) and no roster (it saw nothing, so it cannot say who is there)."""
        single = f"{self.s.track_prefix}0"  # multi_person off: one person, one id
        ok = False
        try:
            dets = self._seen(tick, vetted_views(self.detector.detect(tick)))
            if self.multi is None:
                poses = [self.estimator.estimate(tick, dets, single, self.detector.source)]
            else:
                poses = self.multi.estimate(tick, dets, self.detector.source)
            ok = True
        except Exception as exc:  # a bug or an input the detector cannot handle: OOD, never a crash
            self._failed(exc, tick.seq)
            ids = self.multi.tracker.live_ids() if self.multi is not None else [single]
            poses = [Pose3D(seq=tick.seq, stamp=tick.stamp, human=h, ood=True, ood_reason="internal_error",
                            source=self.detector.source) for h in ids]
        for pose in poses:
            self._publish(pose)
        if ok and self.multi is not None and self._pub_roster is not None:  # after the poses: a consumer has them first
            self._pub_roster.put(encode(Roster(seq=self._roster_seq, stamp=tick.stamp,
                                               humans=sorted(p.human for p in poses),
                                               unaccounted=self.multi.unaccounted, source=self.detector.source,
                                               blind_views=dict(sorted(tick.blind.items())))))
            self._roster_seq += 1
            self.counters.inc("published.roster")
        return poses

    def _seen(self, tick: StereoInput, dets: dict[str, list[Detection2D]]) -> dict[str, list[Detection2D]]:
        """The detections of the views that can see: a blind view's are dropped (a frozen image shows the
        past; view_health.py). A view turning blind or seeing again is logged, up to
        :data:`VIEW_LINES_PER_WINDOW` lines per camera in ERROR_LOG_EVERY_S (a view flickering round the
        threshold must not flood the log; the next line says how many changes went unlogged, and the
        counters ``view.blind.<reason>`` count every blind tick)."""
        now = time.monotonic()
        for cam in sorted(set(tick.blind) | set(self._blind)):
            why = tick.blind.get(cam, "")
            if why:
                self.counters.inc(f"view.blind.{why}")
            if why == self._blind.get(cam, ""):
                continue
            recent = [t for t in self._view_lines.get(cam, []) if now - t < ERROR_LOG_EVERY_S]
            if len(recent) >= VIEW_LINES_PER_WINDOW:
                self._view_lines[cam] = recent
                self._unlogged[cam] = self._unlogged.get(cam, 0) + 1
                continue
            self._view_lines[cam] = recent + [now]
            n = self._unlogged.pop(cam, 0)
            more = f" ({n} changes since the last line went unlogged)" if n else ""
            if why:
                self.log.warning("camera %s is blind (%s) from seq=%d: its detections are dropped and the shield "
                                 "stops until it sees again%s", cam, why, tick.seq, more)
            else:
                self.log.info("camera %s sees again at seq=%d%s", cam, tick.seq, more)
        self._blind = dict(tick.blind)
        return {c: ([] if c in tick.blind else d) for c, d in dets.items()}

    def on_truths(self, truths: list[SimTruth]) -> list[Pose3D]:
        """One simulated tick (every person's truth of one seq)."""
        if self.multi is None:
            return [self.on_truth(t) for t in truths]
        t0 = truths[0]
        return self.on_tick(StereoInput(stamp=t0.stamp, seq=t0.seq, cams=self.estimator.cams, truths=tuple(truths)))

    def on_truth(self, truth: SimTruth) -> Pose3D:
        """Single-person path: the best person per view, under the truth's human id."""
        tick = StereoInput(stamp=truth.stamp, seq=truth.seq, cams=self.estimator.cams, truth=truth)
        try:
            pose = self.estimator.estimate(tick, vetted_views(self.detector.detect(tick)), truth.human,
                                           self.detector.source)
        except Exception as exc:  # a bug or an input the detector cannot handle: OOD, never a crash
            self._failed(exc, truth.seq)
            pose = Pose3D(seq=truth.seq, stamp=truth.stamp, human=truth.human, ood=True,
                          ood_reason="internal_error", source=self.detector.source)
        self._publish(pose)
        return pose

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()
        if self._pub_roster is not None:
            self._pub_roster.undeclare()


def run(ctx: ServiceContext[Pose2DSettings]) -> None:
    s, log = ctx.settings, ctx.log
    calib = fetch_calibration(ctx.session, s, ctx.stop, ctx.counters, log)
    if calib is None:
        return
    node = Pose2DNode(ctx.session, s, calib, ctx.counters, log, ctx.instance)
    if s.backend != "sim":
        from services.pose2d.image_loop import make_view_health, run_images  # image backends: frames paired by seq

        health = make_view_health(s, node, log)
        ctx.ready()
        run_images(ctx, node, health)
        return
    ctx.ready()
    inbox = Inbox(ctx.session, keys.ALL_SIM_TRUTH, SimTruth, ctx.counters, max_age_s=s.stale_s,
                  queue=INPUT_QUEUE, name="truth", logger=log, key_of=lambda m: keys.sim_truth(m.human))
    grouper = TruthGrouper(ctx.counters, s.group_wait_s)
    last_log = time.monotonic()
    try:
        while not ctx.stop.is_set():
            rec = inbox.get(timeout=min(0.1, max(s.group_wait_s, 0.005)))
            now = time.monotonic()
            groups = grouper.add(rec.msg, now) if rec is not None else []
            late = grouper.poll(now)
            for g in groups + ([late] if late else []):
                node.on_truths(g)
            if time.monotonic() - last_log >= s.log_every_s:
                last_log = time.monotonic()
                log.info("triangulation ms p50/p99 %.3f/%.3f; counters %s", *node.estimator.triangulation_ms(),
                         ctx.counters.snapshot())
    finally:
        p50, p99 = node.estimator.triangulation_ms()
        log.info("triangulation ms p50/p99 %.3f/%.3f over %d frames", p50, p99, len(node.estimator.tri_s))
        inbox.undeclare()
        node.close()
