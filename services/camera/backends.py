"""What one tick of the camera service captures: the simulated scene or two real streams."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.camera.calibration_file import load_calibration
from services.camera.config import CameraSettings
from services.camera.render import CellRenderer
from services.camera.rig import PinholeCamera, placed, sim_rig
from services.camera.simulation.scene import Scene, build_scene
from services.camera.simulation.truth import sim_truth
from services.camera.sources import VideoCaptureSource
from shared.base_pose import parse_base_pose
from shared.messages import SimTruth


@dataclass
class Tick:
    stamp: float  # capture time, UNIX s
    images: list[np.ndarray] | None  # per camera (backend order); None: not (yet) rendered
    truths: list[SimTruth] = field(default_factory=list)
    source: str = "camera"
    people: list[np.ndarray] = field(default_factory=list)  # simulator: joints to render


class Backend(Protocol):
    cameras: list[PinholeCamera]
    exhausted: bool
    renders: bool  # True: images come from :meth:`render` (simulator), not from the capture

    def capture(self, k: int, period: float) -> Tick | None: ...

    def render(self, tick: Tick) -> list[np.ndarray] | None: ...

    def close(self) -> None: ...


class SimBackend:
    """The simulated stereo scene (a simulator): the scene at t = k * period, its truth, renders."""

    exhausted = False

    def __init__(self, s: CameraSettings) -> None:
        # The cell (robot, people's scripts, rig, floor) is built round the robot and placed at its base pose.
        self.base = parse_base_pose(s.robot_base)
        self.cameras = [placed(c, self.base) for c in sim_rig(list(s.cams), s.width, s.height, s.cam_distance_m,
                                                              s.cam_height_m, s.cam_separation_deg, s.focal_px,
                                                              s.distortion)]
        self.scene: Scene = build_scene(
            s.scenario, s.seed, list(s.human_ids) or None, h36m_dir=s.h36m_dir, h36m_subject=s.h36m_subject,
            h36m_action=s.h36m_action, h36m_subaction=s.h36m_subaction,
            h36m_place_xy=(s.h36m_place_x, s.h36m_place_y), h36m_yaw_deg=s.h36m_yaw_deg)
        self.renderers = [CellRenderer(c, base=self.base) for c in self.cameras] if s.render else []
        self.renders = bool(self.renderers)
        self.publish_truth = s.publish_truth

    def capture(self, k: int, period: float) -> Tick:
        """The scene at scene time k * period (deterministic per tick index), stamped now."""
        stamp = time.time()
        poses = {h: self.base.to_world(j) for h, j in self.scene.poses_at(k * period).items()}
        truths = [sim_truth(h, self.scene.name, j, self.cameras, k, stamp) for h, j in poses.items()] \
            if self.publish_truth else []
        return Tick(stamp, None, truths, source="simulated", people=list(poses.values()))

    def render(self, tick: Tick) -> list[np.ndarray] | None:
        return [r.render(tick.people) for r in self.renderers] if self.renderers else None

    def close(self) -> None:
        pass


class CaptureBackend:
    """Two OpenCV VideoCapture devices or video files, calibrated by a stereo calibration file."""

    def __init__(self, s: CameraSettings) -> None:
        self.cameras = load_calibration(s.calibration_file)
        specs: list[int | str] = [int(d) for d in s.device_indices] if s.backend == "devices" else list(s.files)
        if len(specs) != len(self.cameras):
            raise ValueError(f"{len(specs)} {s.backend} for {len(self.cameras)} calibrated cameras "
                             f"({[c.cam for c in self.cameras]})")
        size = (self.cameras[0].width, self.cameras[0].height)
        self.source = VideoCaptureSource(s.backend, specs, size, loop=s.files_loop)
        self.kind = "device" if s.backend == "devices" else "file"
        self.renders = False

    @property
    def exhausted(self) -> bool:
        return self.source.exhausted

    def capture(self, k: int, period: float) -> Tick | None:
        cap = self.source.read()
        if cap is None:
            return None
        return Tick(cap.stamp, cap.images, source=self.kind)

    def render(self, tick: Tick) -> list[np.ndarray] | None:
        return tick.images

    def close(self) -> None:
        self.source.close()


def make_backend(s: CameraSettings) -> Backend:
    return SimBackend(s) if s.backend == "sim" else CaptureBackend(s)
