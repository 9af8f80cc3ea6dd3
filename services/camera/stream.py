"""The camera service's loop: capture, publish the simulator truth (safety QoS) and the frames
(bulk QoS) with the same stamp and seq each tick, at a steady rate; serve the calibration."""
from __future__ import annotations

import logging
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
RENDER_SKIP_LATE = 0.5  # periods: a tick this late publishes its truth but renders no images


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


class CameraStream:
    """Publishers, queryable and backend of one running camera service."""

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

    def publish_truth(self, tick: Tick) -> None:
        for truth in tick.truths:
            pub = self.truth_pubs.get(truth.human)
            if pub is None:
                pub = self.truth_pubs[truth.human] = safety_publisher(self.session, keys.sim_truth(truth.human))
            pub.put(encode(truth))
            self.ctx.counters.inc("published.truth")

    def publish_frames(self, tick: Tick, k: int) -> None:
        if self.backend.renders:
            # The truth is out; frames are bulk data. A tick that already runs late drops its
            # images, so the truth (which drives the simulated pipeline) keeps its rate.
            if self.ticker.clock() - self.ticker.due(k) > RENDER_SKIP_LATE * self.period:
                self.ctx.counters.inc("render_skipped")
                return
            tick.images = self.backend.render(tick)
        for cam, frame in frames_of(tick, self.backend, k, self.s.jpeg_quality, self.ctx.counters, self.ctx.log):
            self.frame_pubs[cam].put(encode(frame))
            self.ctx.counters.inc("published.frame")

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
        self.publish_frames(tick, k)
        self.work.add(time.perf_counter() - t0)
        return True

    def log_stats(self, prefix: str) -> None:
        p50, p99 = self.work.percentiles_ms()
        self.ctx.log.info("%s: tick work p50 %.1f ms p99 %.1f ms (period %.1f ms); counters %s",
                          prefix, p50, p99, self.period * 1e3, self.ctx.counters.snapshot())

    def close(self) -> None:
        for pub in [*self.frame_pubs.values(), *self.truth_pubs.values()]:
            pub.undeclare()
        self.queryable.undeclare()
        self.backend.close()


def run(ctx: ServiceContext[CameraSettings]) -> None:
    stream = CameraStream(ctx)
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
