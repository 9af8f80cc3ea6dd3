"""The viewer service: wire -> Foxglove WebSocket (live), or wire -> raw MCAP (record).

Every input goes through an Inbox (validated, rejects counted); the viewer only shows what the
pipeline's own consumers would accept. The calibration (for image keypoints) is fetched from the
camera's queryable in the background, so the viewer starts in any order."""
from __future__ import annotations

import threading

from services.viewer.config import ViewerSettings
from services.viewer.recording import WireRecorder
from services.viewer.viewer import Viewer
from shared import keys
from shared.codec import decode
from shared.errors import WireError
from shared.inbox import Inbox
from shared.messages import Calibration, Frame, Occupancy, Pose3D, ShieldCommand, ShieldStatus
from shared.service import ServiceContext


def fetch_calibration(ctx: ServiceContext[ViewerSettings], viewer: Viewer) -> None:
    while not ctx.stop.is_set() and viewer.calibration is None:
        for reply in ctx.session.get(keys.CALIBRATION, timeout=ctx.settings.calibration_retry_s):
            if reply.ok is None:
                continue
            try:
                viewer.set_calibration(decode(Calibration, reply.ok.payload.to_bytes()))
                return
            except WireError as err:
                ctx.counters.reject(err.reason, keys.CALIBRATION, err.detail, ctx.log)
        ctx.stop.wait(ctx.settings.calibration_retry_s)


def run_live(ctx: ServiceContext[ViewerSettings]) -> None:
    s = ctx.settings
    viewer = Viewer(s.host, s.port, s.scene_mcap, lifetime_s=s.lifetime_s, steps=s.steps,
                    image_every=s.image_every, counters=ctx.counters)
    robot = s.robot
    inboxes = [
        Inbox(ctx.session, keys.ALL_FRAMES, Frame, ctx.counters, queue=8, name="frame", logger=ctx.log),
        Inbox(ctx.session, keys.ALL_POSE3D, Pose3D, ctx.counters, queue=64, name="pose3d", logger=ctx.log),
        Inbox(ctx.session, keys.ALL_OCCUPANCY, Occupancy, ctx.counters, queue=64, name="occupancy", logger=ctx.log),
        Inbox(ctx.session, keys.shield_status(robot), ShieldStatus, ctx.counters, queue=64, name="status", logger=ctx.log),
        Inbox(ctx.session, keys.shield_command(robot), ShieldCommand, ctx.counters, queue=256, name="command",
              logger=ctx.log),
    ]
    cal = threading.Thread(target=fetch_calibration, args=(ctx, viewer), name="calibration", daemon=True)
    cal.start()
    ctx.ready()
    try:
        while not ctx.stop.is_set():
            busy = False
            for inbox in inboxes:
                rec = inbox.get(0.0)
                while rec is not None:
                    busy = True
                    viewer.publish(rec.key, rec.msg)
                    rec = inbox.get(0.0)
            if not busy:
                ctx.stop.wait(0.005)
    finally:
        for inbox in inboxes:
            inbox.undeclare()
        viewer.close()


def run_record(ctx: ServiceContext[ViewerSettings]) -> None:
    rec = WireRecorder(ctx.session, ctx.settings.out, ctx.settings.record_keys)
    ctx.log.info("recording %s to %s", ctx.settings.record_keys, ctx.settings.out)
    ctx.ready()
    try:
        ctx.stop.wait()
    finally:
        rec.close()
        ctx.counters.inc("recorded", rec.count)


def run(ctx: ServiceContext[ViewerSettings]) -> None:
    (run_record if ctx.settings.mode == "record" else run_live)(ctx)
