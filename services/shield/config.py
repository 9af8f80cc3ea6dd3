"""Shield settings (env ``HRC_SHIELD_<FIELD>``, flags ``--field-name``); every field has a safe default.

Times follow docs/notes/shield.md §2.5/§3: a 10 ms cycle, reaction = cycle + transport/controller,
stopping time of a Panda from full speed 0.15-0.3 s, max data age 0.2 s. Human speed is configuration:
2.0 m/s (hand/arm, ISO 13855) is the safe default; 1.6 m/s reproduces the paper's tables."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.base_pose import IDENTITY_SPEC, BasePose, BasePoseSpec, parse_base_pose
from shared.config import CsvList
from shared.reachability import DEPLOYMENT_SPEED

# Phase-1 robot workspace (robot base frame, z up): a column over the base and the
# pick-and-place region in front of it, each "ax ay az bx by bz r" in metres. Covers a Panda's
# reachable volume along its usual table task; configure the real cell's envelope instead.
DEFAULT_WORKSPACE = ["0 0 0 0 0 0.9 0.25", "0.45 -0.35 0.25 0.45 0.35 0.25 0.25"]


class ShieldSettings(BaseSettings):
    """Speed-and-separation shield: robot capsules vs human occupancy, STOP on doubt."""

    model_config = SettingsConfigDict(env_prefix="HRC_SHIELD_", extra="ignore")

    robot: str = Field("panda", description="robot id in hrc/shield/<robot>/...")
    robot_base: BasePoseSpec = Field(IDENTITY_SPEC, description="the robot base's pose in the world (calibration) "
                                     "frame, 'x y z roll pitch yaw' (m, rad; URDF origin: R = Rz(yaw) Ry(pitch) "
                                     "Rx(roll)); the default puts the base at the world origin, axes aligned")
    cycle_s: float = Field(0.010, gt=0.0, le=0.1, description="shield cycle period (s)")
    v_human: float = Field(DEPLOYMENT_SPEED, gt=0.0, description="human speed bound (m/s) for set growth")
    max_data_age_s: float = Field(0.2, gt=0.0, description="occupancy older than this (capture stamp) is stale")
    watchdog_s: float = Field(0.08, gt=0.0, description="no occupancy arrival for this long (s) = missing (2 frame periods at 25 Hz; keeps a hung producer -> STOP under 100 ms)")
    max_future_s: float = Field(0.005, ge=0.0, le=1.0, description="clock skew tolerated between the capture "
                                "clock and the shield's (s): a capture stamp further ahead is refused (future_stamp), "
                                "and every data age is taken as this much older, so the sets grow over the skew "
                                "(one host: 0 skew; NTP on a LAN: about 1 ms; PTP: microseconds)")
    reject_hold_s: float = Field(0.5, ge=0.0, description="a rejection on a key without valid data holds STOP this long")
    reaction_time_s: float = Field(0.02, ge=0.0, description="T_r: cycle + transport + controller (s)")
    stopping_time_s: float = Field(0.2, ge=0.0, description="T_s: robot stopping time from full speed (s)")
    stop_distance_m: float = Field(0.05, ge=0.0, description="STOP when clearance <= this (m)")
    slow_distance_m: float = Field(0.4, ge=0.0, description="SLOW when clearance <= this (m)")
    slow_override: float = Field(0.5, gt=0.0, lt=1.0, description="speed override in SLOW")
    command_validity_s: float = Field(0.03, gt=0.0, description="a command is valid this long after its stamp")
    status_every: int = Field(4, ge=1, description="publish status every n-th cycle (4: 25 Hz)")
    producer_service: str = Field("motion", description="liveliness service name of the occupancy producer")
    require_producer: bool = Field(True, description="STOP while no producer liveliness token is seen")
    robot_model: Literal["panda", "workspace"] = Field(
        "panda", description="panda: simulated Franka Panda + failsafe verification (issue 7); "
        "workspace: static capsule envelope + SSM clearance (foundation)")
    workspace: CsvList = Field(default_factory=lambda: list(DEFAULT_WORKSPACE),
                               description="capsules 'ax ay az bx by bz r' (m, robot base frame), comma-separated")
    # Failsafe verification (robot_model=panda), docs/notes/shield.md §3.
    interval_s: float = Field(0.02, gt=0.0, description="verification interval (s)")
    speed_levels: CsvList = Field(default_factory=lambda: ["1", "0.75", "0.5", "0.25", "0"],
                                  description="candidate path-speed levels, fastest first (0 = brake)")
    nominal_accel: float = Field(2.0, gt=0.0, description="nominal path joint acceleration bound (rad/s^2)")
    nominal_jerk: float = Field(15.0, gt=0.0, description="nominal path joint jerk bound (rad/s^3)")
    transport_s: float = Field(0.005, ge=0.0, description="command transport + controller delay added to data age (s)")
    verify_margin_m: float = Field(0.0, ge=0.0, description="extra clearance required beyond the capsules (m)")
    plan_sample_s: float = Field(0.005, gt=0.0, description="sampling of the plan sent in the command (s)")
    either_model: bool = Field(True, description="conformal sets: an interval is safe if the robot misses the "
                               "conformal set or the worst-case set growing from step 0 (SaRA's multi-model rule)")
    degraded_policy: Literal["stop", "worst_case"] = Field(
        "stop", description="on untrusted data: stop (brake on the last verified plan) or worst_case "
        "(verify against the set growing from the last valid pose, at most SLOW)")
    # ISO/TS 15066 protective separation distance S_p, reported beside the set-based margin.
    sp_robot_speed_mps: float = Field(1.0, ge=0.0, description="v_r: robot speed towards the human (m/s)")
    sp_stopping_distance_m: float = Field(0.1, ge=0.0, description="S_s (B): robot stopping distance (m)")
    sp_intrusion_m: float = Field(0.2, ge=0.0, description="C: intrusion distance (m)")
    sp_sensing_uncertainty_m: float = Field(0.05, ge=0.0, description="Z_d: sensing uncertainty (m)")
    sp_robot_uncertainty_m: float = Field(0.02, ge=0.0, description="Z_r: robot position uncertainty (m)")

    @model_validator(mode="after")
    def _check(self) -> "ShieldSettings":
        if self.slow_distance_m < self.stop_distance_m:
            raise ValueError(f"slow_distance_m={self.slow_distance_m} must be >= stop_distance_m={self.stop_distance_m}")
        if self.reaction_time_s < self.cycle_s:
            raise ValueError(f"reaction_time_s={self.reaction_time_s} must include one cycle_s={self.cycle_s}")
        levels = self.levels()
        if not levels or any(not 0.0 <= x <= 1.0 for x in levels):
            raise ValueError(f"speed_levels={self.speed_levels} must be numbers in [0, 1]")
        if self.command_validity_s < self.cycle_s:
            raise ValueError(f"command_validity_s={self.command_validity_s} shorter than cycle_s={self.cycle_s}")
        return self

    def base_pose(self) -> BasePose:
        """The parsed ``robot_base`` (cached per value)."""
        return parse_base_pose(self.robot_base)

    def levels(self) -> tuple[float, ...]:
        try:
            return tuple(float(x) for x in self.speed_levels)
        except ValueError:
            raise ValueError(f"speed_levels={self.speed_levels} must be numbers") from None
