"""Main loop of the pose2d service for image backends (YOLO): camera frames -> stereo ticks.

Frames of the two triangulation cameras arrive on ``hrc/camera/<cam>/frame``; the pairer joins the two
views of one capture (same seq, stamps within tolerance). A detector slower than the camera keeps up by
dropping: the inbox keeps a short queue, stale frames are rejected by capture stamp, and a pair whose
stamp is already older than ``stale_s`` when its turn comes is skipped (counted), so latency stays
bounded and old images never become poses. Each view's image is checked before detection
(view_health.py): a covered, dark or frozen view is blind for that tick."""
from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.pairing import StereoPairer
from services.pose2d.view_health import ViewHealth, load_references
from shared import keys
from shared.inbox import Inbox
from shared.messages import Frame
from shared.service import ServiceContext

if TYPE_CHECKING:
    from services.pose2d.service import Pose2DNode

FRAME_QUEUE = 4


def frame_image(frame: Frame) -> np.ndarray:
    """BGR uint8 image of a frame (JPEG decoded); ValueError when it cannot be decoded."""
    if frame.encoding == "bgr8":
        return np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3)
    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.shape[:2] != (frame.height, frame.width):
        raise ValueError(f"JPEG of {frame.cam} seq={frame.seq} does not decode to {frame.width}x{frame.height}")
    return img


class SizeMismatch(ValueError):
    """A frame whose size is not its camera's calibrated one: its pixels do not belong to that camera model."""


def stereo_input(pair: Sequence[Frame], cams: tuple[str, ...], health: ViewHealth,
                 sizes: Mapping[str, tuple[int, int]] | None = None) -> StereoInput:
    """The stereo tick of one frame pair: decoded images, and the views whose image cannot show a person
    (``blind``). ValueError when a frame does not decode; SizeMismatch when its width x height is not the
    calibrated ``sizes[cam]`` (a camera reconfigured after calibration: its intrinsics no longer hold, so
    triangulating its pixels would put people in the wrong place)."""
    for f in pair:
        want = (sizes or {}).get(f.cam)
        if want is not None and (f.width, f.height) != want:
            raise SizeMismatch(f"{f.cam} seq={f.seq} is {f.width}x{f.height}, calibrated for {want[0]}x{want[1]}: "
                               "recalibrate, or set the camera back to its calibrated resolution")
    images = {f.cam: frame_image(f) for f in pair}
    checks = {f.cam: health.check(f.cam, images[f.cam], f.source) for f in pair}
    return StereoInput(stamp=pair[0].stamp, seq=pair[0].seq, cams=cams, images=images,
                       blind={c: why for c, why in checks.items() if why})


def calibrated_sizes(node: "Pose2DNode") -> dict[str, tuple[int, int]]:
    return {c.cam: (c.width, c.height) for c in (node.estimator.cam1, node.estimator.cam2)}


def make_view_health(s: Pose2DSettings, node: "Pose2DNode", log: logging.Logger) -> ViewHealth:
    """The image checks of the settings; ValueError for an unusable reference image (before the service is
    ready: a misconfigured occlusion check must not start half-working)."""
    refs = load_references(s.view_reference_dir, calibrated_sizes(node)) if s.view_reference_dir else {}
    if refs:
        log.info("occlusion check against the reference images in %s (at most %.0f %% of their structure lost)",
                 s.view_reference_dir, 100 * s.view_max_occluded)
    return ViewHealth(s.view_min_contrast, s.view_frozen_frames, refs, s.view_max_occluded)


def run_images(ctx: ServiceContext[Pose2DSettings], node: "Pose2DNode", health: ViewHealth) -> None:
    s, log = ctx.settings, ctx.log
    cams = node.estimator.cams
    sizes = calibrated_sizes(node)
    pairer = StereoPairer(cams, ctx.counters)
    inbox = Inbox(ctx.session, keys.ALL_FRAMES, Frame, ctx.counters, max_age_s=s.stale_s, queue=FRAME_QUEUE,
                  name="frame", logger=log, key_of=lambda m: keys.camera_frame(m.cam))
    last_log = time.monotonic()
    try:
        while not ctx.stop.is_set():
            rec = inbox.get(timeout=0.1)
            if rec is not None:
                pair = pairer.add(rec.msg)
                if pair is not None:
                    if time.time() - pair[0].stamp > s.stale_s:
                        ctx.counters.inc("pairs.stale_skipped")
                    else:
                        try:
                            tick = stereo_input(pair, cams, health, sizes)
                        except ValueError as exc:  # no tick, so no roster: the shield stops on silence
                            ctx.counters.reject("shape" if isinstance(exc, SizeMismatch) else "decode",
                                                keys.camera_frame(pair[0].cam), str(exc), log)
                        else:
                            node.on_tick(tick)
            if time.monotonic() - last_log >= s.log_every_s:
                last_log = time.monotonic()
                log.info("triangulation ms p50/p99 %.3f/%.3f; counters %s", *node.estimator.triangulation_ms(),
                         ctx.counters.snapshot())
    finally:
        inbox.undeclare()
        node.close()
