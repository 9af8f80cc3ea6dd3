"""The viewer's output side: Foxglove channels on one SDK context, served on a WebSocket and
optionally written to a scene MCAP. Fed with validated wire messages by key (live or replay)."""
from __future__ import annotations

import json
import logging

import foxglove
import zenoh
from foxglove.channels import CompressedImageChannel, ImageAnnotationsChannel, SceneUpdateChannel
from foxglove.messages import SceneUpdate

from services.viewer import scene
from shared import keys
from shared.messages import Calibration, Frame, Occupancy, Pose3D, Roster, ShieldCommand, ShieldStatus, WireModel
from shared.metrics import Counters

log = logging.getLogger(__name__)

TOPIC_SKELETONS = "/scene/skeletons"
TOPIC_OCCUPANCY = "/scene/occupancy"
TOPIC_ROBOT = "/scene/robot"
TOPIC_STATUS = "/shield/status"
TOPIC_COMMAND = "/shield/command"


def ns(t: float) -> int:
    return int(round(t * 1e9))


class Viewer:
    """Turns wire messages into the scene. ``port`` 0 picks a free port (see :attr:`port`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, scene_mcap: str = "", *, serve: bool = True,
                 lifetime_s: float = 0.5, steps: str = "all", image_every: int = 1,
                 counters: Counters | None = None, name: str = "hrc viewer") -> None:
        self.ctx = foxglove.Context()
        self.counters = counters or Counters()
        self.lifetime_s, self.steps, self.image_every = lifetime_s, steps, image_every
        self.calibration: Calibration | None = None
        self._poses: dict[str, Pose3D] = {}
        self._frames_seen: dict[str, int] = {}
        self._images: dict[str, CompressedImageChannel] = {}
        self._annotations: dict[str, ImageAnnotationsChannel] = {}
        self.skeletons = SceneUpdateChannel(TOPIC_SKELETONS, context=self.ctx)
        self.occupancy = SceneUpdateChannel(TOPIC_OCCUPANCY, context=self.ctx)
        self.robot = SceneUpdateChannel(TOPIC_ROBOT, context=self.ctx)
        self.status = foxglove.Channel(TOPIC_STATUS, context=self.ctx)
        self.command = foxglove.Channel(TOPIC_COMMAND, context=self.ctx)
        self.mcap = foxglove.open_mcap(scene_mcap, allow_overwrite=True, context=self.ctx) if scene_mcap else None
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx) if serve else None
        self.port = self.server.port if self.server is not None else 0
        if self.server is not None:
            log.info("Foxglove WebSocket on ws://%s:%d (open it in Foxglove: Open connection)", host, self.port)
        if scene_mcap:
            log.info("writing the scene to %s", scene_mcap)

    # ------------------------------------------------------------ input
    def set_calibration(self, cal: Calibration) -> None:
        self.calibration = cal
        log.info("calibration of %s: camera keypoints on", [c.cam for c in cal.cameras])

    def publish(self, key: str, msg: WireModel) -> None:
        """Route one validated message to its channels (unknown types are counted and ignored)."""
        if isinstance(msg, Frame):
            self._frame(msg)
        elif isinstance(msg, Pose3D):
            self._pose(msg)
        elif isinstance(msg, Occupancy):
            self.occupancy.log(SceneUpdate(entities=scene.occupancy(msg, self.lifetime_s, self.steps)),
                               log_time=ns(msg.stamp))
        elif isinstance(msg, ShieldStatus):
            self.robot.log(SceneUpdate(entities=[scene.robot(msg, self.lifetime_s)]), log_time=ns(msg.stamp))
            self.status.log(json.dumps(scene.status_json(msg)), log_time=ns(msg.stamp))
        elif isinstance(msg, ShieldCommand):
            self.command.log(json.dumps({"stamp": msg.stamp, "state": msg.state, "speed_override": msg.speed_override,
                                         "reason": msg.reason, "valid_until": msg.valid_until}), log_time=ns(msg.stamp))
        elif isinstance(msg, Calibration):
            self.set_calibration(msg)
        else:
            self.counters.inc(f"ignored.{type(msg).__name__}")
            return
        self.counters.inc(f"shown.{type(msg).__name__}")

    def _frame(self, f: Frame) -> None:
        n = self._frames_seen.get(f.cam, 0)
        self._frames_seen[f.cam] = n + 1
        if n % self.image_every:
            return
        ch = self._images.get(f.cam)
        if ch is None:
            ch = self._images[f.cam] = CompressedImageChannel(f"/camera/{f.cam}/image", context=self.ctx)
        ch.log(scene.image(f), log_time=ns(f.stamp))

    def _pose(self, p: Pose3D) -> None:
        self._poses[p.human] = p
        self.skeletons.log(SceneUpdate(entities=[scene.skeleton(p, self.lifetime_s)]), log_time=ns(p.stamp))
        if self.calibration is None:
            return
        recent = [q for q in self._poses.values() if p.stamp - q.stamp <= self.lifetime_s]
        for cam in self.calibration.cameras:
            ch = self._annotations.get(cam.cam)
            if ch is None:
                ch = self._annotations[cam.cam] = ImageAnnotationsChannel(f"/camera/{cam.cam}/keypoints", context=self.ctx)
            ch.log(scene.keypoints(recent, cam), log_time=ns(p.stamp))

    # ------------------------------------------------------------ end
    def close(self) -> None:
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
        if self.server is not None:
            self.server.stop()
            self.server = None


KEY_TYPES: list[tuple[str, type[WireModel]]] = [
    (keys.ALL_FRAMES, Frame), (keys.ALL_POSE3D, Pose3D), (keys.ALL_OCCUPANCY, Occupancy),
    ("hrc/shield/*/status", ShieldStatus), ("hrc/shield/*/command", ShieldCommand),
    (keys.CALIBRATION, Calibration), (keys.ALL_POSE_ROSTERS, Roster), (keys.OCCUPANCY_ROSTER, Roster),
]


def type_of_key(key: str) -> type[WireModel] | None:
    """The message type a concrete key carries (None: not one the viewer shows)."""
    k = zenoh.KeyExpr(key)
    for pattern, cls in KEY_TYPES:
        if zenoh.KeyExpr(pattern).includes(k):
            return cls
    return None
