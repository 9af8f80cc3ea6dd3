"""Scene building (services/viewer/scene.py), decoded back with protobuf from the SDK's own schema."""
from __future__ import annotations

import numpy as np
import pytest
from foxglove.messages import ImageAnnotations, SceneUpdate
from scipy.spatial.transform import Rotation

from services.viewer import scene
from tests.viewer import samples
from tests.viewer.foxglove_decode import decode


def _decode(msg: object, cls: type) -> object:
    sch = cls.get_schema()
    return decode(sch.name, sch.data, msg.encode())  # type: ignore[attr-defined]


@pytest.mark.parametrize("d", [np.array(v, float) for v in
                               ([0, 0, 1], [0, 0, -1], [1, 0, 0], [0.3, -0.4, 0.1], [1e-7, 0, -1], [-1, 2, -3])])
def test_cylinder_axis_points_along_the_segment(d: np.ndarray) -> None:
    q = scene.z_to(d)
    got = Rotation.from_quat(q).apply([0.0, 0.0, 1.0])  # scipy: (x, y, z, w)
    np.testing.assert_allclose(got, d / np.linalg.norm(d), atol=1e-6)


def test_occupancy_spheres_have_the_message_radii() -> None:
    occ = samples.occupancy(valid=np.array([True] * 8 + [False] * 3))
    ents = _decode(SceneUpdate(entities=scene.occupancy(occ, 0.5)), SceneUpdate).entities
    spheres, capsules = ents[0], ents[1]
    assert spheres.id == "occupancy/h0/spheres" and spheres.frame_id == "world"
    assert len(spheres.spheres) == 8 * occ.centers.shape[1]  # invalid steps are not drawn
    diam = np.array([s.size.x for s in spheres.spheres]).reshape(8, -1)
    np.testing.assert_allclose(diam, 2 * occ.radii[:8], rtol=1e-6)
    pos = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in spheres.spheres]).reshape(8, -1, 3)
    np.testing.assert_allclose(pos, occ.centers[:8])
    # capsules: first and last valid step; a cylinder per non-degenerate part, length = segment length
    a, b = occ.part_joints[:, 0], occ.part_joints[:, 1]
    segs = [np.linalg.norm(occ.centers[s, b] - occ.centers[s, a], axis=1) for s in (0, 7)]
    lengths = np.concatenate([x[x > 1e-9] for x in segs])
    np.testing.assert_allclose(sorted(c.size.z for c in capsules.cylinders), sorted(lengths), rtol=1e-6)
    assert spheres.lifetime.nanos == 500_000_000 and spheres.lifetime.seconds == 0


def test_robot_is_coloured_by_state() -> None:
    for state, rgb in scene.STATE_COLOR.items():
        ent = _decode(SceneUpdate(entities=[scene.robot(samples.status(state), 0.5)]), SceneUpdate).entities[0]
        assert len(ent.cylinders) == 2 and len(ent.spheres) == 4
        c = ent.cylinders[0].color
        assert (round(c.r, 3), round(c.g, 3), round(c.b, 3)) == tuple(round(x, 3) for x in rgb)
        assert ent.texts[0].text.startswith(state)


@pytest.mark.parametrize("dist", [False, True])
def test_keypoints_are_the_calibrated_projection(dist: bool) -> None:
    cal = samples.calibration(dist=dist)
    p = samples.pose()
    cam = cal.cameras[0]
    ann = _decode(scene.keypoints([p], cam), ImageAnnotations)
    pts = np.array([[q.x, q.y] for q in ann.points[0].points])
    # oracle: pinhole by hand, plus OpenCV's radial model k1 r^2 + k2 r^4 written out
    xc = p.joints @ cam.R.T + cam.t
    x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    k1, k2 = cam.dist[0], cam.dist[1]
    f = 1 + k1 * r2 + k2 * r2 * r2
    u = cam.K[0, 0] * x * f + cam.K[0, 2]
    v = cam.K[1, 1] * y * f + cam.K[1, 2]
    np.testing.assert_allclose(pts, np.stack([u, v], axis=1), atol=1e-6)
    assert len(ann.points[1].points) == 2 * len(scene.BONES)


def test_joint_behind_the_camera_is_not_drawn() -> None:
    cam = samples.calibration().cameras[0]
    p = samples.pose()
    joints = p.joints.copy()
    joints[0] = -cam.R.T @ cam.t - 1.0 * cam.R[2]  # one metre behind the optical centre
    px = scene.project(cam, joints)
    assert np.isnan(px[0]).all() and np.isfinite(px[1:]).all()
