"""Settings of the camera service (env ``HRC_CAMERA_<FIELD>``, flags ``--field-name``)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.camera.simulation.scenario import SCENARIOS
from shared.base_pose import IDENTITY_SPEC, BasePoseSpec
from shared.config import CsvList


class CameraSettings(BaseSettings):
    """Camera service: the simulated stereo scene, or two real cameras / video files."""

    model_config = SettingsConfigDict(env_prefix="HRC_CAMERA_", extra="ignore")

    backend: Literal["sim", "devices", "files"] = Field("sim", description="image source")
    rate_hz: float = Field(25.0, gt=0.0, le=120.0, description="publish rate (Hz)")
    cams: CsvList = Field(default_factory=lambda: ["cam0", "cam1"],
                          description="sim camera ids (devices/files: taken from the calibration file)")
    # --- simulator (named as such: its truth goes to hrc/sim/<human>/truth)
    scenario: str = Field("approach_reach", description="scripted scenario (services/camera/simulation/scenario.py)")
    seed: int = Field(0, description="scenario seed (same seed, same motion)")
    human_ids: CsvList = Field(default_factory=list, description="ids of the scenario's people (empty: h0, h1, ...)")
    width: int = Field(640, ge=64, le=4096, description="sim image width (px)")
    height: int = Field(480, ge=48, le=4096, description="sim image height (px)")
    focal_px: float = Field(470.0, gt=0.0, description="sim focal length (px)")
    distortion: bool = Field(False, description="sim cameras get mild radial distortion")
    cam_distance_m: float = Field(3.6, gt=0.5, description="sim cameras' distance from the cell centre")
    cam_height_m: float = Field(2.4, gt=0.0, description="sim cameras' height")
    cam_separation_deg: float = Field(70.0, ge=10.0, le=170.0, description="angle between the sim cameras")
    robot_base: BasePoseSpec = Field(IDENTITY_SPEC, description="sim: where the simulated cell's robot stands in the "
                                     "world (calibration) frame, 'x y z roll pitch yaw' (m, rad, as the shield's "
                                     "robot_base): people's scripts, cameras and floor are built round the robot")
    render: bool = Field(True, description="render and publish sim images (off: truth only, for benchmarks)")
    publish_truth: bool = Field(True, description="publish the simulator truth (hrc/sim/<human>/truth)")
    h36m_dir: str = Field("", description="Human3.6M folder: replay a recorded motion instead of the script")
    h36m_subject: str = Field("S5", description="H3.6M subject to replay (S5: the motion model's test subject)")
    h36m_action: str = Field("walking", description="H3.6M action to replay")
    h36m_subaction: int = Field(1, ge=1, le=2, description="H3.6M subaction")
    h36m_place_x: float = Field(2.0, description="replayed motion's centre, world x (m)")
    h36m_place_y: float = Field(0.0, description="replayed motion's centre, world y (m)")
    h36m_yaw_deg: float = Field(0.0, description="rotation of the replayed motion about z (deg)")
    # --- encoding
    jpeg_quality: int = Field(80, ge=10, le=100, description="JPEG quality of published frames")
    # --- real backends
    calibration_file: str = Field("", description="stereo calibration (OpenCV YAML/JSON); required for devices/files")
    device_indices: CsvList = Field(default_factory=lambda: ["0", "1"], description="VideoCapture device indices")
    files: CsvList = Field(default_factory=list, description="two video files (one per camera, calibration order)")
    files_loop: bool = Field(True, description="rewind the video files at their end")

    @model_validator(mode="after")
    def _check(self) -> "CameraSettings":
        if self.backend in ("devices", "files") and not self.calibration_file:
            raise ValueError(f"backend={self.backend!r} needs calibration_file (HRC_CAMERA_CALIBRATION_FILE)")
        if self.backend == "files" and len(self.files) < 1:
            raise ValueError("backend='files' needs files=<left.mp4>,<right.mp4>")
        if self.backend == "devices":
            bad = [d for d in self.device_indices if not d.strip().isdigit()]
            if bad:
                raise ValueError(f"device_indices must be integers, got {bad}")
        if self.backend == "sim" and not self.cams:
            raise ValueError("cams must name at least one camera")
        if self.backend == "sim" and not self.h36m_dir and self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; known: {', '.join(sorted(SCENARIOS))}")
        return self
