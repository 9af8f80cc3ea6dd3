"""Algorithm 1 against hand-worked sequences (K_I = 3, K_P = 2, N_req = 2, one joint).

Poses are (x, 0, 0); the tagging predictor returns M = [H[-1] + 10, H[-1] + 20] (in x), so every
expected buffer below was worked out by hand from the paper's lines 7-17."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.motion.constant_velocity import ConstantVelocityPredictor
from services.motion.pipeline import Algorithm1

NAN = math.nan
I3 = np.eye(3)


class TagPredictor:
    """means[k] = H[-1] + 10 (k + 1) in x; covs[k] = C[-1] + (k + 1) I. Records its inputs."""

    name = "tag"
    k_in, k_pred, dt = 3, 2, 0.04

    def __init__(self) -> None:
        self.calls: list[np.ndarray] = []

    def predict(self, poses, covs, valid=None):
        self.calls.append(poses.copy())
        step = np.array([[10.0, 0, 0]]) * np.arange(1, 3)[:, None, None]
        return poses[-1][None] + step, covs[-1][None] + np.arange(1, 3)[:, None, None, None] * I3


def pose(x: float) -> np.ndarray:
    return np.array([[x, 0.0, 0.0]])


COV = 0.1 * I3[None]


def hx(alg: Algorithm1) -> list[float]:
    return [float(p[0, 0]) for p in alg.h_poses]


def mx(res) -> list[float]:
    return [float(m[0, 0]) for m in res.means]


def same(a: list[float], b: list[float]) -> bool:
    return len(a) == len(b) and all((math.isnan(x) and math.isnan(y)) or x == y for x, y in zip(a, b))


def test_hand_worked_sequence():
    pred = TagPredictor()
    score = {"s": 0.0}
    slu_inputs: list[np.ndarray] = []

    def slu(poses, covs):
        slu_inputs.append(poses.copy())
        return score["s"]

    alg = Algorithm1(pred, n_req=2, slu=slu, tau_mot=1.0, num_joints=1,
                     hold_last_pose=False)  # the paper's strict line 10 (hand-worked)
    assert list(alg.v) == [0, 0, 0] and np.isnan(alg.m_mean).all() and alg.h_len == 0  # line 1

    # (input x or None=OOD, slu score, expected H x, expected v, expected M x, predicted, accepted)
    seq = [
        (1, 0, [1], [0, 0, 1], [NAN, NAN], False, False),  # buffer-fill guard
        (2, 0, [1, 2], [0, 1, 1], [NAN, NAN], False, False),
        (None, 0, [1, 2, NAN], [1, 1, 0], [NAN, NAN], True, False),  # OOD: append M[0] = NaN
        (4, 0, [2, NAN, 4], [1, 0, 1], [NAN, NAN], True, False),  # finite, but N_req fails
        (5, 0, [NAN, 4, 5], [0, 1, 1], [15, 25], True, True),  # accept
        (None, 0, [4, 5, 15], [1, 1, 0], [25, NAN], True, False),  # append M[0]=15, shift
        (None, 0, [5, 15, 25], [1, 0, 0], [NAN, NAN], True, False),
        (None, 0, [15, 25, NAN], [0, 0, 0], [NAN, NAN], True, False),  # M ran out: NaN into H
        (9, 0, [25, NAN, 9], [0, 0, 1], [NAN, NAN], True, False),
        (10, 0, [NAN, 9, 10], [0, 1, 1], [20, 30], True, True),  # N_req valid poses again
        (11, 5.0, [9, 10, 11], [1, 1, 1], [30, NAN], True, False),  # s_mot > tau_mot: shift
        (12, 0, [10, 11, 12], [1, 1, 1], [22, 32], True, True),
    ]
    for i, (x, s, h, v, m, predicted, accepted) in enumerate(seq, 1):
        score["s"] = s
        res = alg.step(None if x is None else pose(x), None if x is None else COV, x is not None)
        assert same(hx(alg), h), (i, hx(alg), h)
        assert list(alg.v.astype(int)) == v, (i, alg.v)
        assert same(mx(res), m), (i, mx(res), m)
        assert (res.predicted, res.accepted, res.pose_valid) == (predicted, accepted, x is not None), i
        assert res.motion_ood == (s > 1.0)
        assert list(res.valid) == [not math.isnan(y) for y in m]
    # f_mot and SLU_mot only ran once H was full (from tick 3 on), on exactly H
    assert len(pred.calls) == len(slu_inputs) == len(seq) - 2
    assert same([float(p[0, 0]) for p in pred.calls[-1]], [10, 11, 12])
    # the OOD branch appended M[0] with its covariance: tick 6 took M[0] of tick 5 (C = 0.1 I + 1 I)
    alg2 = Algorithm1(TagPredictor(), n_req=2, num_joints=1)
    for x in (1, 2, 3):
        alg2.step(pose(x), COV, True)
    alg2.step(None, None, False)
    assert np.allclose(alg2.h_covs[-1], 1.1 * I3) and hx(alg2) == [2, 3, 13]


def test_valid_flag_with_nan_pose_is_ood():
    alg = Algorithm1(TagPredictor(), n_req=2, num_joints=1)
    for x in (1, 2, 3):
        res = alg.step(pose(x), COV, True)
    assert res.accepted and mx(res) == [13, 23]
    res = alg.step(pose(NAN), COV, True)  # flagged valid but NaN: never valid
    assert not res.pose_valid and hx(alg) == [2, 3, 13] and same(mx(res), [23, NAN])
    res = alg.step(pose(5), COV, False)  # a pose given with pose_valid False is not used
    assert hx(alg) == [3, 13, 23] and same(mx(res), [NAN, NAN])


def test_non_finite_or_refused_prediction_is_not_accepted():
    class Refusing(TagPredictor):
        def predict(self, poses, covs, valid=None):
            raise ValueError("bad input")

    class NanPredictor(TagPredictor):
        def predict(self, poses, covs, valid=None):
            m, c = super().predict(poses, covs, valid)
            m[1] = np.nan
            return m, c

    for p in (Refusing(), NanPredictor()):
        alg = Algorithm1(p, n_req=1, num_joints=1)
        for x in (1, 2, 3, 4):
            res = alg.step(pose(x), COV, True)
        assert res.predicted and not res.accepted and not res.prediction_finite and not res.valid.any()


def test_n_req_one_accepts_right_after_one_valid_pose():
    alg = Algorithm1(TagPredictor(), n_req=1, num_joints=1, hold_last_pose=False)  # strict line 10
    for x in (1, 2):
        alg.step(pose(x), COV, True)
    res = alg.step(None, None, False)
    assert not res.accepted and same(hx(alg), [1, 2, NAN])
    res = alg.step(pose(7), COV, True)
    assert res.accepted and mx(res) == [17, 27]


def test_with_constant_velocity_on_linear_motion():
    """Predictions fed back during OOD ticks continue the line exactly (the paper's intent)."""
    dt, vel = 0.04, np.array([1.0, -0.5, 0.2])
    truth = lambda k: np.tile(np.array([0.3, 0.1, 1.0]) + vel * k * dt, (13, 1))  # noqa: E731
    cv = ConstantVelocityPredictor(k_in=4, k_pred=3, dt=dt, window=2, accel_psd=0.0)
    alg = Algorithm1(cv, n_req=2)
    cov = np.broadcast_to(1e-6 * I3, (13, 3, 3))
    for k in range(4):
        res = alg.step(truth(k), cov, True)
    assert res.accepted and np.allclose(res.means, [truth(4), truth(5), truth(6)], atol=1e-12)
    res = alg.step(None, None, False)  # k = 4 OOD: H gets the predicted truth(4)
    assert np.allclose(alg.h_poses[-1], truth(4)) and not res.accepted
    assert np.allclose(res.means[:2], [truth(5), truth(6)]) and list(res.valid) == [True, True, False]
    res = alg.step(truth(5), cov, True)  # one valid pose: N_req = 2 not met yet
    assert not res.accepted and list(res.valid) == [True, False, False]
    res = alg.step(truth(6), cov, True)
    assert res.accepted and np.allclose(res.means, [truth(7), truth(8), truth(9)], atol=1e-12)


def test_rejects_bad_configuration():
    with pytest.raises(ValueError):
        Algorithm1(TagPredictor(), n_req=4, num_joints=1)
    alg = Algorithm1(TagPredictor(), n_req=1, num_joints=1, hold_last_pose=False)  # strict line 10
    with pytest.raises(ValueError):
        alg.step(np.zeros((2, 3)), np.zeros((2, 3, 3)), True)
