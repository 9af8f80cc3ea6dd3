"""Algorithm 1 of the paper (uncertainty-aware human pose pipeline), one instance per person.

State, exactly as in the paper: pose buffer H (the last K_I poses with covariances), validity buffer
v (K_I flags, initialised to 0), motion buffer M (K_P predicted steps, initialised to NaN). Per tick:

1. valid pose: append (P_k, C_k) to H, v_k = 1; OOD pose (or none): append M[0] to H, v_k = 0
   (line 7-10; M[0] is this tick's predicted pose, NaN if the buffer ran out).
2. |H| < K_I: wait (line 11).
3. Predict from H and score it with SLU_mot (lines 12-13).
4. Accept iff s_mot <= tau_mot and the last N_req flags are all 1 (line 14), and, our addition, the
   prediction is finite (a predictor signals "cannot predict from this input" with NaN or a
   ValueError). Else shift M left by one and mark the vacated last slot NaN (line 17).

M[k] is the prediction for ``tick time + (k + 1) dt``. The class is pure (no I/O, no clock), so it
can be tested against hand-worked sequences and replayed offline.

DEVIATION from the paper (explicit, configurable, default on: ``hold_last_pose=True``): the paper's
line 10 appends M[0] even when it is NaN (M ran out after K_P rejected ticks). A NaN row in H makes
every later f_mot(H) NaN until it has left H (K_I = 50 ticks: the "NaN cascade"), although valid
poses arrive again. With ``hold_last_pose`` a NaN M[0] is replaced by the last finite pose of H with
covariance ``hold_cov_m2 * I`` (default 1 m^2: sigma = 1 m, the top of the model's covariance-feature
range, i.e. "no information") and v_k = 0, which is how the model's training marks a missing frame
(pose held, covariance inflated, validity 0; training/estimated_inputs.py). v_k = 0 still blocks
acceptance for N_req ticks exactly as in the paper; only the NaN propagation is removed.
``hold_last_pose=False`` is the paper's strict variant.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.motion.predictor import Predictor
from shared.joints import NUM_JOINTS
from shared.messages import MAX_EXTENT_M

# SLU_mot hook: (H poses [K_I, J, 3], H covs [K_I, J, 3, 3]) -> OOD score (larger = more OOD).
MotionOODScore = Callable[[np.ndarray, np.ndarray], float]


@dataclass(frozen=True)
class StepResult:
    """What one tick did. ``means``/``covs`` are copies of M after the tick (NaN = invalid slot)."""

    pose_valid: bool  # v_k of this tick
    predicted: bool  # H was full and f_mot ran
    accepted: bool  # M replaced by the new prediction
    motion_ood: bool  # s_mot > tau_mot (only meaningful when predicted)
    score: float | None  # s_mot; None when SLU_mot did not run or there is none
    prediction_finite: bool  # f_mot returned finite means and covariances
    m_age: int  # ticks since M was last accepted: M[k] is the (k + 1 + m_age)-step prediction made then
    means: np.ndarray  # [K_P, J, 3]
    covs: np.ndarray  # [K_P, J, 3, 3]

    @property
    def valid(self) -> np.ndarray:
        """[K_P] slots of M holding a prediction (not NaN)."""
        return np.isfinite(self.means).all(axis=(1, 2)) & np.isfinite(self.covs).all(axis=(1, 2, 3))


class Algorithm1:
    """Paper Algorithm 1 for one person. ``slu`` None: no SLU_mot, every input counts as ID."""

    def __init__(
        self,
        predictor: Predictor,
        n_req: int,
        *,
        slu: MotionOODScore | None = None,
        tau_mot: float = math.inf,
        num_joints: int = NUM_JOINTS,
        hold_last_pose: bool = True,
        hold_cov_m2: float = 1.0,
    ) -> None:
        if not hold_cov_m2 > 0.0:
            raise ValueError(f"hold_cov_m2={hold_cov_m2} must be > 0")
        if not 1 <= n_req <= predictor.k_in:
            raise ValueError(f"n_req={n_req} must be in [1, k_in={predictor.k_in}]")
        self.predictor = predictor
        self.k_in = predictor.k_in
        self.k_pred = predictor.k_pred
        self.n_req = n_req
        self.slu = slu
        self.tau_mot = tau_mot
        self.num_joints = num_joints
        self.hold_last_pose = hold_last_pose  # deviation from line 10, see the module docstring
        self.hold_cov_m2 = hold_cov_m2
        self.held = 0  # ticks where a NaN M[0] was replaced by the held pose (deviation counter)
        j = num_joints
        # H as a sliding window: the last `filled` rows are the buffer, oldest first.
        self._h_pose = np.full((self.k_in, j, 3), np.nan)
        self._h_cov = np.full((self.k_in, j, 3, 3), np.nan)
        self._filled = 0
        self.v = np.zeros(self.k_in, dtype=bool)  # line 1: v <- 0_{K_I}
        self.m_mean = np.full((self.k_pred, j, 3), np.nan)  # line 1: M <- NaN
        self.m_cov = np.full((self.k_pred, j, 3, 3), np.nan)
        self.m_age = 0

    # ------------------------------------------------------------------ state views
    @property
    def h_poses(self) -> np.ndarray:
        """H poses [|H|, J, 3], oldest first (copy)."""
        return self._h_pose[self.k_in - self._filled:].copy()

    @property
    def h_covs(self) -> np.ndarray:
        return self._h_cov[self.k_in - self._filled:].copy()

    @property
    def h_len(self) -> int:
        return self._filled

    # ------------------------------------------------------------------ one tick
    def step(self, pose: np.ndarray | None, cov: np.ndarray | None, pose_valid: bool) -> StepResult:
        """Run one tick. ``pose_valid`` False (OOD / missing / watchdog) takes the OOD branch; a pose
        flagged valid but absent or non-finite is taken as OOD too (never valid by accident)."""
        shape = (self.num_joints, 3)
        if pose_valid and pose is not None and cov is not None:
            pose = np.asarray(pose, dtype=np.float64)
            cov = np.asarray(cov, dtype=np.float64)
            if pose.shape != shape or cov.shape != shape + (3,):
                raise ValueError(f"pose {pose.shape} / cov {cov.shape} must be {shape} / {shape + (3,)}")
            valid = bool(np.isfinite(pose).all() and np.isfinite(cov).all())
        else:
            valid = False
        if valid:
            self._append(pose, cov, True)  # line 8
        else:
            self._append(*self._ood_fill(), False)  # line 10 (M[0]; held pose if M[0] is NaN and enabled)

        if self._filled < self.k_in:  # line 11: wait until H is full
            return self._result(valid, predicted=False, accepted=False, ood=False, score=None, finite=False)

        poses, covs = self._h_pose.copy(), self._h_cov.copy()
        means, pcovs, finite = self._predict(poses, covs)  # line 12
        score = None
        s = -math.inf
        if self.slu is not None:  # line 13
            s = float(self.slu(poses, covs))
            score = s
        motion_ood = not (s <= self.tau_mot)  # NaN score counts as OOD
        last_valid = bool(self.v[self.k_in - self.n_req:].all())
        accepted = (not motion_ood) and last_valid and finite  # line 14
        if accepted:
            self.m_mean, self.m_cov = means.copy(), pcovs.copy()  # line 15
            self.m_age = 0
        else:  # line 17: continue on the prior prediction
            self.m_mean[:-1] = self.m_mean[1:]
            self.m_cov[:-1] = self.m_cov[1:]
            self.m_mean[-1] = np.nan
            self.m_cov[-1] = np.nan
            self.m_age += 1
        return self._result(valid, predicted=True, accepted=accepted, ood=motion_ood, score=score, finite=finite)

    # ------------------------------------------------------------------ helpers
    def _ood_fill(self) -> tuple[np.ndarray, np.ndarray]:
        """What line 10 appends: M[0], or (deviation) the last finite pose of H with a large covariance."""
        m0, c0 = self.m_mean[0], self.m_cov[0]
        if not self.hold_last_pose or (np.isfinite(m0).all() and np.isfinite(c0).all()):
            return m0, c0
        rows = self._h_pose[self.k_in - self._filled:]
        finite = np.isfinite(rows).all(axis=(1, 2))
        if not finite.any():  # nothing to hold yet (start-up): the paper's NaN
            return m0, c0
        self.held += 1
        last = rows[np.flatnonzero(finite)[-1]]
        return last.copy(), np.broadcast_to(self.hold_cov_m2 * np.eye(3), (self.num_joints, 3, 3)).copy()

    def _append(self, pose: np.ndarray, cov: np.ndarray, valid: bool) -> None:
        self._h_pose[:-1] = self._h_pose[1:]
        self._h_cov[:-1] = self._h_cov[1:]
        self.v[:-1] = self.v[1:]
        self._h_pose[-1] = pose
        self._h_cov[-1] = cov
        self.v[-1] = valid
        self._filled = min(self._filled + 1, self.k_in)

    def _predict(self, poses: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """f_mot(H); a ValueError (the learned model's "bad input") counts as a non-finite prediction."""
        nan_m = np.full((self.k_pred, self.num_joints, 3), np.nan)
        nan_c = np.full((self.k_pred, self.num_joints, 3, 3), np.nan)
        try:
            means, pcovs = self.predictor.predict(poses, covs, self.v.copy())
        except ValueError:
            return nan_m, nan_c, False
        means = np.asarray(means, dtype=np.float64)
        pcovs = np.asarray(pcovs, dtype=np.float64)
        if means.shape != nan_m.shape or pcovs.shape != nan_c.shape:
            raise ValueError(f"predictor {self.predictor.name} returned {means.shape}/{pcovs.shape}, "
                             f"expected {nan_m.shape}/{nan_c.shape}")
        # means beyond any cell are as unusable as NaN (and the wire refuses them: shared.messages.MAX_EXTENT_M)
        finite = bool(np.isfinite(means).all() and np.isfinite(pcovs).all() and np.abs(means).max() <= MAX_EXTENT_M)
        return means, pcovs, finite

    def _result(self, valid: bool, *, predicted: bool, accepted: bool, ood: bool, score: float | None,
                finite: bool) -> StepResult:
        return StepResult(pose_valid=valid, predicted=predicted, accepted=accepted, motion_ood=ood,
                          score=score, prediction_finite=finite, m_age=self.m_age,
                          means=self.m_mean.copy(), covs=self.m_cov.copy())
