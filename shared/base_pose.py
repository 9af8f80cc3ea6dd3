"""Where the robot stands in the world frame (the calibration's, docs/wire.md): one rigid pose, two users.

The shield checks separation in the robot's base frame, where its kinematics, workspace envelope and path
live: each person's sets are moved into the base frame (a rigid motion keeps every radius) and the robot's
capsules go back to the world frame for the status, so viewers draw robot and people in one frame. The camera
simulator builds its cell (people's scripts, camera rig, floor and base mark) around the robot and places that
cell in the world with the same pose, so a simulated run exercises the frame handling a real rig needs.

The pose follows the URDF ``<origin xyz rpy>`` convention: the base origin at (x, y, z) in the world (m) and
R_world_base = Rz(yaw) Ry(pitch) Rx(roll) (rad, fixed axes)."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated

import numpy as np
from pydantic import AfterValidator

from shared.config import parse_floats

IDENTITY_SPEC = "0 0 0 0 0 0"


@dataclass(frozen=True)
class BasePose:
    """The robot base in the world: ``rotation`` R_world_base [3, 3], ``origin`` [3] (m, world); ``is_identity``
    (the default placement) lets both transforms hand their input back untouched."""

    rotation: np.ndarray
    origin: np.ndarray
    is_identity: bool

    def to_base(self, points_world: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> base frame: R^T (p - origin)."""
        if self.is_identity:
            return points_world
        return (points_world - self.origin) @ self.rotation

    def to_world(self, points_base: np.ndarray) -> np.ndarray:
        """Base-frame points [..., 3] -> world: R p + origin."""
        if self.is_identity:
            return points_base
        return points_base @ self.rotation.T + self.origin


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) (URDF / ROS fixed-axis roll-pitch-yaw). numpy only: the shield's image
    carries no scipy."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


@lru_cache(maxsize=8)
def parse_base_pose(spec: str) -> BasePose:
    """``'x y z roll pitch yaw'`` (m, rad) -> BasePose; refuses anything else with the expected form."""
    vals = parse_floats(spec, 6, "robot base pose", "'x y z roll pitch yaw' (m, rad: the base's URDF origin "
                        "in the world frame)")
    rot = rotation_rpy(*vals[3:])
    rot.setflags(write=False)
    origin = np.array(vals[:3])
    origin.setflags(write=False)
    return BasePose(rot, origin, not any(vals))


WORLD_ORIGIN = parse_base_pose(IDENTITY_SPEC)  # the default placement: base frame = world frame


def _checked_spec(spec: str) -> str:
    parse_base_pose(spec)  # a malformed pose is refused when the settings load, with the expected form
    return spec


# A settings field holding a base pose spec ('x y z roll pitch yaw'), validated at load.
BasePoseSpec = Annotated[str, AfterValidator(_checked_spec)]
