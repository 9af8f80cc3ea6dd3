"""Algorithm 1's line 10 under a run-out motion buffer: the paper's strict variant vs our documented
deviation (``hold_last_pose``, services/motion/pipeline.py docstring).

Oracle: hand-worked buffers (K_I = 3, K_P = 2, one joint); the predictor returns NaN whenever its
input holds a NaN (as the learned model does), so the strict variant's cascade is observable."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.motion.pipeline import Algorithm1

I3 = np.eye(3)
COV = 0.1 * I3[None]


class NanPropagatingPredictor:
    """means[k] = H[-1] + 10 (k + 1) in x, NaN if any input is NaN (like a neural net)."""

    name = "nanprop"
    k_in, k_pred, dt = 3, 2, 0.04

    def predict(self, poses, covs, valid=None):
        step = np.array([[10.0, 0, 0]]) * np.arange(1, 3)[:, None, None]
        means = poses[-1][None] + step
        c = covs[-1][None] + np.arange(1, 3)[:, None, None, None] * I3
        if not (np.isfinite(poses).all() and np.isfinite(covs).all()):
            means = np.full_like(means, np.nan)
        return means, c


def pose(x: float) -> np.ndarray:
    return np.array([[x, 0.0, 0.0]])


def run(hold: bool) -> tuple[Algorithm1, list]:
    """3 valid poses, 3 OOD ticks (M runs out after 2), then valid poses again."""
    alg = Algorithm1(NanPropagatingPredictor(), n_req=1, num_joints=1, hold_last_pose=hold, hold_cov_m2=4.0)
    seq = [1, 2, 3, None, None, None, 7, 8, 9, 10]
    out = [alg.step(None if x is None else pose(x), None if x is None else COV, x is not None) for x in seq]
    return alg, out


def test_strict_paper_variant_cascades_nan_until_it_leaves_h():
    alg, out = run(hold=False)
    # tick 3 (first OOD): M = [13, 23] from tick 2 -> H gets 13; ticks 4, 5: M[0] = 23 then NaN.
    # Ticks 5-7 have the NaN of tick 5 in H -> non-finite prediction; valid poses 7, 8 are wasted.
    assert [r.accepted for r in out] == [False, False, True, False, False, False, False, False, True, True]
    assert [r.prediction_finite for r in out[5:8]] == [False, False, False]
    assert alg.held == 0


def test_hold_last_pose_keeps_h_finite_and_marks_v_zero():
    alg, out = run(hold=True)
    # tick 5: M[0] is NaN -> H gets the last finite pose of H (23, appended at tick 4) with 4 I, v = 0.
    assert alg.held == 1
    assert all(r.prediction_finite for r in out[2:])
    # v = 0 still blocks acceptance (N_req = 1): ticks 3-5 rejected, accepted again on tick 6 (pose 7).
    assert [r.accepted for r in out] == [False, False, True, False, False, False, True, True, True, True]
    alg2 = Algorithm1(NanPropagatingPredictor(), n_req=1, num_joints=1, hold_cov_m2=4.0)
    for x in (1, 2, 3, None, None, None):
        alg2.step(None if x is None else pose(x), None if x is None else COV, x is not None)
    assert [float(p[0, 0]) for p in alg2.h_poses] == [13.0, 23.0, 23.0]
    assert list(alg2.v) == [False, False, False]
    np.testing.assert_array_equal(alg2.h_covs[-1], 4.0 * I3[None])


def test_hold_needs_a_finite_pose_and_positive_cov():
    alg = Algorithm1(NanPropagatingPredictor(), n_req=1, num_joints=1)
    alg.step(None, None, False)  # start-up: nothing to hold -> the paper's NaN
    assert math.isnan(alg.h_poses[-1][0, 0]) and alg.held == 0
    with pytest.raises(ValueError):
        Algorithm1(NanPropagatingPredictor(), n_req=1, num_joints=1, hold_cov_m2=0.0)


def test_the_predictor_sees_which_frames_were_held():
    """The learned model is trained and calibrated with held frames flagged 0 (training/estimated_inputs.py,
    bench_conformal): Algorithm 1 hands it the same flags, not a window of ones."""
    seen = []

    class Recording(NanPropagatingPredictor):
        def predict(self, poses, covs, valid=None):
            seen.append(None if valid is None else np.asarray(valid).copy())
            return super().predict(poses, covs, valid)

    alg = Algorithm1(Recording(), n_req=1, num_joints=1, hold_last_pose=True, hold_cov_m2=1.0)
    pose, cov = np.zeros((1, 3)), np.tile(1e-4 * I3, (1, 1, 1))
    for _ in range(3):
        alg.step(pose, cov, True)
    alg.step(None, None, False)  # M[0] is fed back (line 10): not a measurement
    assert seen[0].tolist() == [True, True, True] and seen[-1].tolist() == [True, True, False]
