"""The camera service's loop: capture, publish the simulator truth (safety QoS) and the frames
(bulk QoS, from a worker thread) with the same stamp and seq each tick, at a steady rate; serve
the calibration."""
from __future__ import annotations

import logging
import threading
import time

import zenoh

from services.camera.backends import Backend, Tick, make_backend
from services.camera.calibration_server import serve_calibration
from services.camera.config import CameraSettings
from services.camera.render import encode_jpeg
from services.camera.rig import calibration
from services.camera.ticker import RateTicker
from shared import keys
from shared.codec import encode
from shared.messages import Frame
from shared.metrics import Counters, CycleTimer
from shared.service import ServiceContext
from shared.zenoh_session import bulk_publisher, safety_publisher

STATS_EVERY_S = 10.0


def frames_of(tick: Tick, backend: Backend, seq: int, quality: int, counters: Counters,
              log: logging.Logger) -> list[tuple[str, Frame]]:
    """JPEG frames of one tick; images whose size disagrees with the calibration are rejected."""
    out = []
    for cam, img in zip(backend.cameras, tick.images or []):
        h, w = img.shape[:2]
        if (w, h) != (cam.width, cam.height):
            counters.reject("size_mismatch", keys.camera_frame(cam.cam),
                            f"image {w}x{h}, calibration {cam.width}x{cam.height}", log)
            continue
        out.append((cam.cam, Frame(seq=seq, stamp=tick.stamp, cam=cam.cam, width=w, height=h, encoding="jpeg",
                                   data=encode_jpeg(img, quality), source=tick.source)))
    return out


class FrameWorker:
    """Renders (simulator), JPEG-encodes and publishes frames on its own thread.

    The tick loop hands over each tick and goes straight back to its schedule, so slow images never
    delay the truth (which drives the simulated pipeline). A mailbox of one: a tick still waiting
    when the next arrives is dropped and counted ``frames_dropped`` (frames are drop-if-late data).
    OpenCV releases the GIL while it draws and encodes, so this runs beside the tick loop."""

    def __init__(self, backend: Backend, pubs: dict[str, zenoh.Publisher], quality: int, counters: Counters,
                 log: logging.Logger) -> None:
        self.backend, self.pubs, self.quality = backend, pubs, quality
        self.counters, self.log = counters, log
        self.timer = CycleTimer(1.0)
        self._pending: tuple[Tick, int] | None = None
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="camera-frames", daemon=True)
        self._thread.start()

    def submit(self, tick: Tick, k: int) -> None:
        with self._cv:
            if self._pending is not None:
                self.counters.inc("frames_dropped")
            self._pending = (tick, k)
            self._cv.notify()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                tick, k = self._pending  # type: ignore[misc]
                self._pending = None
            t0 = time.perf_counter()
            try:
                if self.backend.renders:
                    tick.images = self.backend.render(tick)
                for cam, frame in frames_of(tick, self.backend, k, self.quality, self.counters, self.log):
                    self.pubs[cam].put(encode(frame))
                    self.counters.inc("published.frame")
            except Exception:  # one bad image must not end the frame stream
                self.counters.inc("frame_errors")
                self.log.exception("rendering/publishing frames of tick %d failed", k)
            self.timer.add(time.perf_counter() - t0)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout=2.0)


class CameraStream:
    """Publishers, queryable, frame worker and backend of one running camera service."""

    def __init__(self, ctx: ServiceContext[CameraSettings]) -> None:
        self.ctx = ctx
        self.s = ctx.settings
        self.backend = make_backend(self.s)
        for c in self.backend.cameras:
            keys.camera_frame(c.cam)  # refuses ids that cannot be a key chunk, at start
        self.session: zenoh.Session = ctx.session
        self.queryable = serve_calibration(self.session, calibration(self.backend.cameras), ctx.counters, ctx.log)
        self.frame_pubs = {c.cam: bulk_publisher(self.session, keys.camera_frame(c.cam)) for c in self.backend.cameras}
        self.truth_pubs: dict[str, zenoh.Publisher] = {}
        self.period = 1.0 / self.s.rate_hz
        self.ticker = RateTicker(self.period)
        self.work = CycleTimer(self.period)
        self.frames = FrameWorker(self.backend, self.frame_pubs, self.s.jpeg_quality, ctx.counters, ctx.log)
        self.send_frames = self.backend.renders or self.s.backend != "sim"

    def publish_truth(self, tick: Tick) -> None:
        for truth in tick.truths:
            pub = self.truth_pubs.get(truth.human)
            if pub is None:
                pub = self.truth_pubs[truth.human] = safety_publisher(self.session, keys.sim_truth(truth.human))
            pub.put(encode(truth))
            self.ctx.counters.inc("published.truth")

    def step(self, k: int) -> bool:
        """Tick ``k``: capture and publish. False when the source has ended (files without loop)."""
        t0 = time.perf_counter()
        tick = self.backend.capture(k, self.period)
        if tick is None:
            if self.backend.exhausted:
                self.ctx.log.info("video files ended (files_loop off): stopping")
                return False
            self.ctx.counters.inc("capture_failed")
            return True
        self.publish_truth(tick)
        if self.send_frames:
            self.frames.submit(tick, k)
        self.work.add(time.perf_counter() - t0)
        return True

    def log_stats(self, prefix: str) -> None:
        p50, p99 = self.work.percentiles_ms()
        f50, f99 = self.frames.timer.percentiles_ms()
        self.ctx.log.info("%s: tick p50 %.1f p99 %.1f ms, frames (render+jpeg+put) p50 %.1f p99 %.1f ms "
                          "(period %.1f ms); counters %s", prefix, p50, p99, f50, f99, self.period * 1e3,
                          self.ctx.counters.snapshot())

    def close(self) -> None:
        self.frames.close()
        for pub in [*self.frame_pubs.values(), *self.truth_pubs.values()]:
            pub.undeclare()
        self.queryable.undeclare()
        self.backend.close()


def run(ctx: ServiceContext[CameraSettings]) -> None:
    stream = CameraStream(ctx)
    ctx.ready()
    s = ctx.settings
    ctx.log.info("camera backend %s: %s at %.1f Hz, render=%s", s.backend,
                 [c.cam for c in stream.backend.cameras], s.rate_hz, s.render)
    last_stats = time.monotonic()
    try:
        while (k := stream.ticker.wait(ctx.stop)) is not None:
            if stream.ticker.late:
                ctx.counters.inc("late", stream.ticker.late)
                stream.ticker.late = 0
            if not stream.step(k):
                break
            if time.monotonic() - last_stats >= STATS_EVERY_S:
                stream.log_stats("running")
                last_stats = time.monotonic()
    finally:
        stream.log_stats("stopped")
        stream.close()
