"""H3.6M: Rodrigues, FK against a hand-checked pose and bone lengths, world restore, windows."""
from __future__ import annotations

import numpy as np
import pytest

from shared.h36m import expmap_to_rotmat, forward_kinematics
from shared.h36m.skeleton import OFFSETS_MM, PARENTS

from tests.motion.conftest import requires_h36m


def test_rodrigues_orthonormal_and_identity() -> None:
    r = np.random.default_rng(0).normal(size=(100, 3))
    m = expmap_to_rotmat(r)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)
    np.testing.assert_array_equal(expmap_to_rotmat(np.zeros(3)), np.eye(3))


def test_fk_hand_checked_pose() -> None:
    rot = np.zeros((1, 32, 3))
    rest = forward_kinematics(rot)[0]
    # Rest pose: head top straight above the root by the sum of spine/neck/head offsets.
    np.testing.assert_allclose(rest[15], [0, 0.1 + 233.383263 + 257.077681 + 121.134938 + 115.002227, 0])
    np.testing.assert_allclose(rest[3], [-132.948591, -442.894612 - 454.206447, 0])
    # Rotate the R hip by +90° about z (row vectors: p = o·R): the knee offset (0,-l,0) maps to (-l,0,0).
    rot[0, 1] = [0, 0, np.pi / 2]
    pose = forward_kinematics(rot)[0]
    np.testing.assert_allclose(pose[2], [-132.948591 - 442.894612, 0, 0], atol=1e-9)
    np.testing.assert_allclose(pose[3], [-132.948591 - 442.894612 - 454.206447, 0, 0], atol=1e-9)
    np.testing.assert_allclose(pose[7], rest[7])  # other leg untouched


def test_fk_bone_lengths_fixed_and_duplicates() -> None:
    rot = np.random.default_rng(1).normal(size=(20, 32, 3))
    rot[:, 0] = 0
    pos = forward_kinematics(rot)
    for j in range(1, 32):
        length = np.linalg.norm(pos[:, j] - pos[:, PARENTS[j]], axis=-1)
        np.testing.assert_allclose(length, np.linalg.norm(OFFSETS_MM[j]), atol=1e-9)
    for j in (0, 1, 6, 11):
        np.testing.assert_allclose(pos[:, j], np.broadcast_to(pos[0, j], pos[:, j].shape), atol=1e-9)
    for dup, src in ((16, 13), (24, 13), (20, 19), (23, 22), (28, 27), (31, 30)):
        np.testing.assert_allclose(pos[:, dup], pos[:, src], atol=1e-6)


@requires_h36m
def test_world_sequence_is_levelled_and_anatomical() -> None:
    from shared.h36m import load_world_sequence
    from shared.joints import JOINT_INDEX as J

    seq = load_world_sequence("S5", "walking", 1, fps=50)
    assert seq.shape[1:] == (13, 3)
    feet = seq[:, [J["l_ankle"], J["r_ankle"]], 2].min(1)
    assert np.percentile(feet, 95) - np.percentile(feet, 5) < 0.06  # one floor plane
    assert (seq[:, J["head"], 2] > seq[:, [J["l_ankle"], J["r_ankle"]], 2].max(1)).all()
    hips = 0.5 * (seq[:, J["l_hip"]] + seq[:, J["r_hip"]])
    speed = np.median(np.linalg.norm(np.diff(hips[:, :2], axis=0), axis=1) * 50)
    assert 0.5 < speed < 1.5
    # Anatomical sides: person faces along their velocity; right = forward × up.
    vel = np.diff(hips, axis=0)[:, :2]
    fwd = np.concatenate([vel, np.zeros((len(vel), 1))], 1)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    side = seq[1:, J["r_hip"]] - seq[1:, J["l_hip"]]
    moving = np.linalg.norm(vel, axis=1) > 0.01
    assert (np.einsum("ij,ij->i", right[moving], side[moving]) > 0).mean() > 0.9
    thigh = np.linalg.norm(seq[:, J["l_knee"]] - seq[:, J["l_hip"]], axis=1)
    np.testing.assert_allclose(thigh, 0.442894413, atol=1e-5)


@requires_h36m
def test_literature_windows_and_zero_velocity_reference() -> None:
    """h36m_protocol.md §2.4: 24.3/45.3/77.5/89.7 mm (11 exact), constant velocity 14.7/38.3/96.7/127.7."""
    from services.motion.evaluation.baselines import constant_velocity, zero_velocity
    from services.motion.evaluation.metrics import at_horizons, mpjpe_per_frame
    from services.motion.evaluation.protocols import literature_test_windows

    windows = literature_test_windows()
    exact = [w for w in windows.values() if w.status == "exact"]
    assert len(exact) == 11 and all(len(w.windows_mm) == 256 for w in exact)
    assert windows["discussion"].status == "missing" and windows["directions"].status == "approx"
    zv = np.mean([at_horizons(mpjpe_per_frame(zero_velocity(w.windows_mm[:, :50], 10), w.windows_mm[:, 50:60]))
                  for w in exact], 0)
    cv = np.mean([at_horizons(mpjpe_per_frame(constant_velocity(w.windows_mm[:, :50], 10), w.windows_mm[:, 50:60]))
                  for w in exact], 0)
    np.testing.assert_allclose(zv, [24.3, 45.3, 77.5, 89.7], atol=0.2)
    np.testing.assert_allclose(cv, [14.7, 38.3, 96.7, 127.7], atol=0.2)


def test_literature_starts_deterministic_and_in_range() -> None:
    from services.motion.evaluation.protocols import literature_starts

    a = literature_starts(1000, 1200)
    assert a == literature_starts(1000, 1200)
    assert len(a[0]) == len(a[1]) == 128
    assert min(a[0]) >= 16 and max(a[0]) < 850 and max(a[1]) < 1050


def test_missing_data_message(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from shared.h36m import H36MDataMissingError, resolve_data_dir

    monkeypatch.setenv("HRC_H36M_DIR", str(tmp_path))
    with pytest.raises(H36MDataMissingError, match="h3.6m.zip"):
        resolve_data_dir()
