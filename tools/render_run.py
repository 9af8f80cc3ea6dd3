"""See a run: record what flows on the wire into a video (and a PNG of the last composite).

    python -m tools.render_run --duration 10 --out out/run.mp4 [--zenoh-connect tcp/127.0.0.1:7447]

Top row: the camera images with the simulator truth (green) and the triangulated pose3d (magenta,
projected with the served calibration). Bottom: a top view (x-y) and a side view (x-z) of the cell
(world = robot base frame): people, occupancy spheres (step 0 filled, last step outlined), the
robot's link capsules from the shield status, and the shield state. Any stream may be absent; bad
messages are decoded with ``shared.codec.decode``, counted and skipped.
"""
from __future__ import annotations

import argparse
import collections
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from services.camera.rig import PinholeCamera
from services.camera.ticker import RateTicker
from shared import keys
from shared.base_pose import IDENTITY_SPEC, WORLD_ORIGIN, BasePose, parse_base_pose
from shared.codec import decode
from shared.errors import WireError
from shared.joints import JOINT_INDEX as J
from shared.messages import Calibration, Frame, Occupancy, Pose3D, ShieldStatus, SimTruth, WireModel

log = logging.getLogger("render_run")

PANEL = (640, 480)  # camera panel size (w, h)
VIEW = (640, 400)  # each 3D view panel
TRUTH_COL = (60, 170, 60)
POSE_COL = (200, 40, 200)
OCC_COL = (40, 140, 240)
ROBOT_COL = (90, 90, 90)
STATE_COL = {"CONTINUE": (60, 170, 60), "SLOW": (0, 190, 230), "STOP": (40, 40, 220)}
SKELETON = (
    ("head", "l_shoulder"), ("head", "r_shoulder"), ("l_shoulder", "r_shoulder"),
    ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
    ("l_shoulder", "l_hip"), ("r_shoulder", "r_hip"), ("l_hip", "r_hip"),
    ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"),
)
_BONES = tuple((J[a], J[b]) for a, b in SKELETON)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
STATUS_LINES = 7  # fixed height of the text bar, so every composite has the same size


@dataclass
class Snapshot:
    """The latest message of each stream (what one composite shows)."""

    frames: dict[str, Frame] = field(default_factory=dict)
    truths: dict[str, SimTruth] = field(default_factory=dict)
    poses: dict[str, Pose3D] = field(default_factory=dict)
    occupancy: dict[str, Occupancy] = field(default_factory=dict)
    status: dict[str, ShieldStatus] = field(default_factory=dict)
    calibration: Calibration | None = None
    bad: dict[str, int] = field(default_factory=dict)


# ---------------------------------------------------------------- drawing


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.5,
          color: tuple[int, int, int] = (20, 20, 20), thick: int = 1) -> None:
    cv2.putText(img, s, org, _FONT, scale, (255, 255, 255), thick + 3, cv2.LINE_AA)
    cv2.putText(img, s, org, _FONT, scale, color, thick, cv2.LINE_AA)


def _skeleton2d(img: np.ndarray, uv: np.ndarray, ok: np.ndarray, color: tuple[int, int, int], r: int) -> None:
    for a, b in _BONES:
        if ok[a] and ok[b]:
            cv2.line(img, tuple(int(x) for x in np.round(uv[a])), tuple(int(x) for x in np.round(uv[b])),
                     color, 2, cv2.LINE_AA)
    for j in np.nonzero(ok)[0]:
        cv2.circle(img, tuple(int(x) for x in np.round(uv[j])), r, color, -1, cv2.LINE_AA)


def decode_image(frame: Frame) -> np.ndarray | None:
    if frame.encoding == "bgr8":
        return np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, 3).copy()
    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    return img


def camera_panel(cam: str, snap: Snapshot, now: float) -> np.ndarray:
    """One camera image (or a grey 'no frame' panel) with truth and pose3d keypoints drawn on it."""
    frame = snap.frames.get(cam)
    img = decode_image(frame) if frame is not None else None
    if img is None:
        w, h = PANEL
        if snap.calibration is not None:
            try:
                cm = snap.calibration.camera(cam)
                w, h = cm.width, cm.height
            except KeyError:
                pass
        img = np.full((h, w, 3), 200, np.uint8)
        _text(img, "no frame" if frame is None else "undecodable frame", (20, h // 2), 0.8)
    for truth in snap.truths.values():
        if cam in truth.cams:
            c = truth.cams.index(cam)
            _skeleton2d(img, truth.joints2d[c], truth.in_view[c], TRUTH_COL, 3)
    camera = None
    if snap.calibration is not None:
        try:
            camera = PinholeCamera.from_model(snap.calibration.camera(cam))
        except KeyError:
            camera = None
    for pose in snap.poses.values():
        if pose.joints is None or camera is None:
            continue
        uv, _, ok = camera.project(pose.joints)
        _skeleton2d(img, uv, ok, (40, 40, 220) if pose.ood else POSE_COL, 4)
    sx, sy = PANEL[0] / img.shape[1], PANEL[1] / img.shape[0]
    if (sx, sy) != (1.0, 1.0):
        img = cv2.resize(img, PANEL, interpolation=cv2.INTER_AREA)
    label = cam if frame is None else f"{cam}  seq {frame.seq}  age {1e3 * (now - frame.stamp):.0f} ms"
    _text(img, label, (10, 22), 0.55)
    legend = "truth (green)" + ("  pose3d (magenta)" if camera is not None else "  pose3d: no calibration")
    _text(img, legend, (10, PANEL[1] - 12), 0.45)
    return img


class OrthoView:
    """Orthographic view of the robot cell: axes (i, j) of the robot's base frame on the image's (right, up).
    World points are moved into the base frame first (``base``: the shield's robot_base), so the plan views
    show the cell the same way wherever the calibration put the robot."""

    def __init__(self, axes: tuple[int, int], lo: tuple[float, float], hi: tuple[float, float],
                 size: tuple[int, int] = VIEW, base: BasePose = WORLD_ORIGIN) -> None:
        self.axes = axes
        self.base = base
        self.size = size
        self.scale = min(size[0] / (hi[0] - lo[0]), size[1] / (hi[1] - lo[1]))
        self.lo = np.array(lo, float)
        self.hi = np.array(hi, float)

    def px(self, p: np.ndarray) -> np.ndarray:
        """Pixels of world points [..., 3]."""
        return self._view_px(self.base.to_base(np.asarray(p, float)))

    def _view_px(self, p: np.ndarray) -> np.ndarray:
        p = p[..., list(self.axes)]
        u = (p[..., 0] - self.lo[0]) * self.scale
        v = self.size[1] - (p[..., 1] - self.lo[1]) * self.scale
        return np.stack([u, v], axis=-1)

    def pt(self, p: np.ndarray) -> tuple[int, int]:
        uv = self.px(p)
        return int(round(float(uv[0]))), int(round(float(uv[1])))

    def blank(self, title: str) -> np.ndarray:
        img = np.full((self.size[1], self.size[0], 3), 245, np.uint8)
        for i in range(2):
            for x in np.arange(np.ceil(self.lo[i] * 2) / 2, self.hi[i] + 1e-9, 0.5):
                a = np.zeros(3)
                b = np.zeros(3)
                a[self.axes[i]] = b[self.axes[i]] = x
                a[self.axes[1 - i]], b[self.axes[1 - i]] = self.lo[1 - i], self.hi[1 - i]
                col = (170, 170, 170) if abs(x) < 1e-9 else (222, 222, 222)
                ua, ub = (tuple(int(round(float(c))) for c in self._view_px(q)) for q in (a, b))
                cv2.line(img, ua, ub, col, 1, cv2.LINE_AA)
        _text(img, title, (10, 22), 0.55)
        return img


# Both views span x in [-1.5, 5] m (robot at 0, people start ~3-4 m out) at the panel's aspect.
def plan_views(base: BasePose = WORLD_ORIGIN) -> tuple[OrthoView, OrthoView]:
    """The top (x-y) and side (x-z) views of the cell round the robot at ``base`` (default: the world origin)."""
    return (OrthoView((0, 1), (-1.5, -2.03), (5.0, 2.03), base=base),
            OrthoView((0, 2), (-1.5, -0.2), (5.0, 3.86), base=base))


TOP, SIDE = plan_views()


def _capsule(img: np.ndarray, view: OrthoView, a: np.ndarray, b: np.ndarray, r: float,
             color: tuple[int, int, int], filled: bool) -> None:
    rad = max(int(round(r * view.scale)), 1)
    pa, pb = view.pt(a), view.pt(b)
    if filled:
        cv2.line(img, pa, pb, color, 2 * rad, cv2.LINE_AA)
        cv2.circle(img, pa, rad, color, -1, cv2.LINE_AA)
        cv2.circle(img, pb, rad, color, -1, cv2.LINE_AA)
    else:
        cv2.circle(img, pa, rad, color, 1, cv2.LINE_AA)
        cv2.circle(img, pb, rad, color, 1, cv2.LINE_AA)


def world_panel(view: OrthoView, title: str, snap: Snapshot) -> np.ndarray:
    img = view.blank(title)
    overlay = img.copy()  # translucent fills: step-0 spheres and robot capsules
    outlines: list[tuple[tuple[int, int], int]] = []  # last-step spheres, drawn crisp on top
    for occ in snap.occupancy.values():
        last = occ.centers.shape[0] - 1
        for s in sorted({0, last}):
            if not occ.valid[s]:
                continue
            for j in range(occ.centers.shape[1]):
                rad = max(int(round(float(occ.radii[s, j]) * view.scale)), 1)
                if s == 0:
                    cv2.circle(overlay, view.pt(occ.centers[s, j]), rad, OCC_COL, -1, cv2.LINE_AA)
                else:
                    outlines.append((view.pt(occ.centers[s, j]), rad))
    for st in snap.status.values():
        for a, b, r in zip(st.link_a, st.link_b, st.link_r):
            _capsule(overlay, view, a, b, float(r), ROBOT_COL, True)
    img = cv2.addWeighted(overlay, 0.35, img, 0.65, 0.0)
    for c, rad in outlines:
        cv2.circle(img, c, rad, OCC_COL, 1, cv2.LINE_AA)
    for st in snap.status.values():
        for a, b, r in zip(st.link_a, st.link_b, st.link_r):
            _capsule(img, view, a, b, float(r), (60, 60, 60), False)
    for truth in snap.truths.values():
        uv = view.px(truth.joints)
        _skeleton2d(img, uv, np.ones(len(uv), bool), TRUTH_COL, 3)
    for pose in snap.poses.values():
        if pose.joints is not None:
            uv = view.px(pose.joints)
            _skeleton2d(img, uv, np.ones(len(uv), bool), (40, 40, 220) if pose.ood else POSE_COL, 3)
    cv2.circle(img, view.pt(view.base.origin), 4, (0, 0, 0), -1)  # the robot base
    return img


def status_lines(snap: Snapshot, now: float) -> list[tuple[str, tuple[int, int, int]]]:
    lines: list[tuple[str, tuple[int, int, int]]] = []
    if not snap.status:
        lines.append(("shield: no status", (40, 40, 40)))
    for robot, st in sorted(snap.status.items()):
        sep = "-" if st.min_separation_m is None else f"{st.min_separation_m:.2f} m"
        age = "-" if st.data_age_s is None else f"{1e3 * st.data_age_s:.0f} ms"
        lines.append((f"{robot}: {st.state}  sep {sep}  data age {age}  ({st.reason})",
                      STATE_COL.get(st.state, (40, 40, 40))))
    for h, p in sorted(snap.poses.items()):
        lines.append((f"pose3d {h}: {'OOD ' + p.ood_reason if p.ood else 'valid'} ({p.source})",
                      (40, 40, 220) if p.ood else POSE_COL))
    for h, o in sorted(snap.occupancy.items()):
        lines.append((f"occupancy {h}: {o.mode} K={o.centers.shape[0] - 1} "
                      f"horizon {o.t_offsets[-1]:.2f} s{' fallback' if o.fallback else ''}", OCC_COL))
    if snap.bad:
        lines.append(("bad messages: " + ", ".join(f"{k} {v}" for k, v in sorted(snap.bad.items())), (40, 40, 220)))
    return lines


def render_composite(snap: Snapshot, now: float | None = None,
                     views: tuple[OrthoView, OrthoView] = (TOP, SIDE)) -> np.ndarray:
    """One composite image (BGR) of everything in ``snap``; works with any stream absent."""
    now = time.time() if now is None else now
    cams = [c.cam for c in snap.calibration.cameras] if snap.calibration is not None else []
    cams += sorted(c for c in snap.frames if c not in cams)
    if not cams:
        cams = ["cam0", "cam1"]
    top = np.hstack([camera_panel(c, snap, now) for c in cams[:2]] +
                    ([np.full((PANEL[1], PANEL[0], 3), 200, np.uint8)] if len(cams) == 1 else []))
    frame = "" if views[0].base.is_identity else ", robot base frame"
    bottom = np.hstack([world_panel(views[0], f"top view{frame} (x right, y up)", snap),
                        world_panel(views[1], f"side view{frame} (x right, z up)", snap)])
    lines = status_lines(snap, now)[:STATUS_LINES]
    bar = np.full((24 * STATUS_LINES + 16, top.shape[1], 3), 255, np.uint8)
    for i, (s, col) in enumerate(lines):
        _text(bar, s, (10, 24 * (i + 1)), 0.6, col, 2 if i == 0 else 1)
    return np.vstack([top, bottom, bar])


# ---------------------------------------------------------------- recording

STREAMS: tuple[tuple[str, type[WireModel], str], ...] = (
    (keys.ALL_FRAMES, Frame, "frames"),
    (keys.ALL_SIM_TRUTH, SimTruth, "truths"),
    (keys.ALL_POSE3D, Pose3D, "poses"),
    (keys.ALL_OCCUPANCY, Occupancy, "occupancy"),
    (f"{keys.ROOT}/shield/*/status", ShieldStatus, "status"),
)
ID_CHUNK = 2  # hrc/<kind>/<camera|human|robot>/...: the chunk naming the stream's entity


class Collector:
    """Keeps the latest valid message per key of every stream (Zenoh callbacks only decode)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.snap = Snapshot()
        self.bad: collections.Counter[str] = collections.Counter()
        self.received: collections.Counter[str] = collections.Counter()

    def handle(self, key: str, payload: bytes, cls: type[WireModel], attr: str) -> None:
        with self._lock:
            self.received[attr] += 1
        try:
            msg = decode(cls, payload)
        except WireError as err:
            with self._lock:
                self.bad[f"{attr}.{err.reason}"] += 1
            return
        with self._lock:
            getattr(self.snap, attr)[keys.chunk(key, ID_CHUNK)] = msg

    def set_calibration(self, cal: Calibration) -> None:
        with self._lock:
            self.snap.calibration = cal

    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(dict(self.snap.frames), dict(self.snap.truths), dict(self.snap.poses),
                            dict(self.snap.occupancy), dict(self.snap.status), self.snap.calibration,
                            dict(self.bad))


def fetch_calibration(session, timeout_s: float = 1.0) -> Calibration | None:  # type: ignore[no-untyped-def]
    for reply in session.get(keys.CALIBRATION, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            return decode(Calibration, reply.ok.payload.to_bytes())
        except WireError as err:
            log.warning("bad calibration reply: %s", err)
    return None


def record(session, duration_s: float | None, out: Path, fps: float,  # type: ignore[no-untyped-def]
           stop: threading.Event | None = None, base: BasePose = WORLD_ORIGIN) -> dict[str, int]:
    """Subscribe, write one composite per 1/fps to ``out`` (mp4v) until ``duration_s`` passed (None:
    until ``stop`` is set), then the last composite as a PNG beside it. ``base``: the robot base pose the
    plan views are drawn round."""
    col = Collector()
    views = plan_views(base)

    def handler(cls: type[WireModel], attr: str):  # type: ignore[no-untyped-def]
        return lambda sample: col.handle(str(sample.key_expr), sample.payload.to_bytes(), cls, attr)

    subs = [session.declare_subscriber(k, handler(cls, attr)) for k, cls, attr in STREAMS]
    out.parent.mkdir(parents=True, exist_ok=True)
    writer: cv2.VideoWriter | None = None
    size = (0, 0)
    ticker = RateTicker(1.0 / fps)
    stop = stop or threading.Event()
    timer = threading.Timer(duration_s, stop.set) if duration_s else None
    if timer is not None:
        timer.daemon = True
        timer.start()

    def calibration_loop() -> None:  # off the video loop: a get waits up to its timeout
        while not stop.is_set():
            cal = fetch_calibration(session, 1.0)
            if cal is not None:
                col.set_calibration(cal)
                return
            stop.wait(1.0)

    threading.Thread(target=calibration_loop, name="calibration", daemon=True).start()
    written = 0
    img = None
    try:
        while True:
            k = ticker.wait(stop)
            if k is None:
                break
            img = render_composite(col.snapshot(), views=views)
            if writer is None:
                writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (img.shape[1], img.shape[0]))
                if not writer.isOpened():
                    raise RuntimeError(f"cannot open a video writer for {out}")
                size = (img.shape[1], img.shape[0])
            if (img.shape[1], img.shape[0]) != size:  # a camera joined later with another size
                img = cv2.resize(img, size)
            # Missed ticks repeat the composite so the video's clock stays the wall clock.
            for _ in range(1 + ticker.late):
                writer.write(img)
                written += 1
            ticker.late = 0
    finally:
        stop.set()  # also ends the calibration thread
        if timer is not None:
            timer.cancel()
        for s in subs:
            s.undeclare()
        if writer is not None:
            writer.release()
    if img is not None:
        cv2.imwrite(str(out.with_suffix(".png")), img)
    with col._lock:
        return {"video_frames": written, **{f"received.{k}": v for k, v in col.received.items()},
                **{f"bad.{k}": v for k, v in col.bad.items()}}


def main(argv: list[str] | None = None) -> int:
    from shared.logs import setup_logging
    from shared.zenoh_session import ZenohConfig, open_session

    p = argparse.ArgumentParser(prog="python -m tools.render_run", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C/SIGTERM)")
    p.add_argument("--out", type=Path, default=Path("out/run.mp4"),
                   help="video file (a .png of the last composite is written beside it)")
    p.add_argument("--fps", type=float, default=12.5, help="composites per second")
    p.add_argument("--zenoh-connect", default=None, help="router endpoint(s), comma-separated")
    p.add_argument("--robot-base", default=os.environ.get("HRC_SHIELD_ROBOT_BASE", IDENTITY_SPEC),
                   help="the robot base's pose in the world, 'x y z roll pitch yaw' (default: the shield's "
                        "HRC_SHIELD_ROBOT_BASE): the plan views are drawn in the base frame")
    ns = p.parse_args(argv)
    base = parse_base_pose(ns.robot_base)
    setup_logging("render_run")
    zc = ZenohConfig() if ns.zenoh_connect is None else ZenohConfig(connect=ns.zenoh_connect)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())  # finish the video file cleanly
    session = open_session(zc)
    try:
        stats = record(session, ns.duration, ns.out, ns.fps, stop, base)
    finally:
        session.close()
    log.info("wrote %s and %s: %s", ns.out, ns.out.with_suffix(".png"), stats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
