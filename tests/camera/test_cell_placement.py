"""The simulated cell is built round the robot and placed in the world at the robot base pose (the same
``robot_base`` the shield takes): moving the base moves people, cameras and floor together, so every image and
pixel stays the same while everything published in world coordinates (truth, calibration) moves with it."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from services.camera.backends import SimBackend
from services.camera.config import CameraSettings
from services.camera.rig import PinholeCamera
from shared.base_pose import parse_base_pose

MOVED = "0.7 -1.2 0.1 0.05 -0.03 2.0"


def _run(base: str, ticks=(0, 40, 90)) -> tuple[SimBackend, list]:
    b = SimBackend(CameraSettings(robot_base=base, scenario="two_person"))
    return b, [b.capture(k, 0.04) for k in ticks]


def test_moving_the_base_moves_the_whole_cell() -> None:
    a, ta = _run("0 0 0 0 0 0")
    b, tb = _run(MOVED)
    pose = parse_base_pose(MOVED)
    for x, y in zip(ta, tb, strict=True):
        assert [t.human for t in x.truths] == [t.human for t in y.truths]
        for tx, ty in zip(x.truths, y.truths, strict=True):
            np.testing.assert_allclose(ty.joints, tx.joints @ pose.rotation.T + pose.origin, atol=1e-12)
            assert not np.allclose(ty.joints, tx.joints)
            np.testing.assert_allclose(ty.joints2d, tx.joints2d, atol=1e-6)  # same pixels in every view
            np.testing.assert_array_equal(ty.in_view, tx.in_view)
        for ix, iy in zip(a.render(x), b.render(y), strict=True):
            np.testing.assert_array_equal(ix, iy)  # floor, base mark and people drawn where they were
    # The published calibration projects the published (world) truth onto the same pixels.
    for cam_a, cam_b in zip(a.cameras, b.cameras, strict=True):
        assert isinstance(cam_b, PinholeCamera)
        np.testing.assert_allclose(cam_b.position, pose.to_world(cam_a.position), atol=1e-9)
        for tx, ty in zip(ta[1].truths, tb[1].truths, strict=True):
            np.testing.assert_allclose(cam_b.project(ty.joints)[0], cam_a.project(tx.joints)[0], atol=1e-6)


def test_a_malformed_base_is_refused_at_start() -> None:
    with pytest.raises(ValidationError, match="x y z roll pitch yaw"):
        CameraSettings(robot_base="1 2 3 4")
