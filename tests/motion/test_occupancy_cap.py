"""Conformal cells are capped at the ISO 13855 ball where that is smaller (sound under the speed
bound); where the conformal ball is smaller it is kept."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.motion.iso13855 import SphereSets
from services.motion.occupancy_builder import predicted_sets


@dataclass
class FixedRadii:
    r: np.ndarray
    epsilon: float = 0.01
    calibration_id: str = "test"

    def radii(self, covs: np.ndarray) -> np.ndarray:
        return self.r


def test_iso_cap_per_cell():
    k, j = 4, 13
    t = np.arange(k + 1) * 0.04
    iso = SphereSets(t, np.zeros((k + 1, j, 3)), np.add.outer(2.0 * t, np.full(j, 0.05)), np.ones(k + 1, bool))
    means = np.ones((k, j, 3))
    conf_r = np.full((k, j), 0.10)
    conf_r[:, 5] = 9.0  # a huge conformal ball (prediction from held frames): ISO wins
    out = predicted_sets(iso, means, np.tile(np.eye(3), (k, j, 1, 1)), FixedRadii(conf_r), iso_cap=True).sets
    assert np.allclose(out.radii[1:, 5], iso.radii[1:, 5]) and np.allclose(out.centers[1:, 5], 0.0)
    small = iso.radii[1:, 0] > 0.10  # the conformal ball is smaller: kept with its own centre
    assert np.allclose(out.radii[1:, 0][small], 0.10) and np.allclose(out.centers[1:, 0][small], 1.0)
    assert (out.radii[1:] <= iso.radii[1:] + 1e-12).all()


def test_a_ball_larger_than_any_cell_falls_back_to_iso():
    """The wire refuses radii beyond shared.messages.MAX_EXTENT_M; a prediction that uncertain says nothing,
    so its step is the ISO set (fallback), not a message the service could not build."""
    from services.motion.occupancy_builder import MAX_SET_RADIUS_M, occupancy_message

    k, j = 4, 13
    t = np.arange(k + 1) * 0.04
    iso = SphereSets(t, np.zeros((k + 1, j, 3)), np.add.outer(2.0 * t, np.full(j, 0.05)), np.ones(k + 1, bool))
    conf_r = np.full((k, j), 0.10)
    conf_r[2, 7] = 2 * MAX_SET_RADIUS_M
    built = predicted_sets(iso, np.ones((k, j, 3)), np.tile(np.eye(3), (k, j, 1, 1)), FixedRadii(conf_r))
    assert built.fallback and np.allclose(built.sets.radii[3], iso.radii[3])
    assert np.allclose(built.sets.radii[[1, 2, 4], 0], 0.10)
    occupancy_message("h0", 0, 1.7e9, built.sets, mode="conformal", v_max=2.0, model_id="m")  # builds
