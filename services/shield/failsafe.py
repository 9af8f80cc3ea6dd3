"""The failsafe cycle (SARA shield's scheme, re-implemented from its description; shield.md §2.1, §3).

Each cycle, candidates from fastest to standstill: one cycle steering the path velocity toward a
speed level, then the braking model to rest. Each candidate is verified interval by interval
(default 20 ms) until rest: the robot's swept link capsules of the interval against the human
body-part capsules of the same absolute interval, grown to its end (services/shield/separation.py).
The fastest verified candidate is executed; if none verifies, the robot keeps executing the last
verified plan, whose tail brakes to rest, so the executed motion is always part of a verified plan.

Swept link capsule over [t_k, t_k+1]: each endpoint p(t) stays in the ball at the midpoint of
p(t_k), p(t_k+1) with radius |p(t_k+1) - p(t_k)| / 2 + alpha dt^2 / 8 (chord bound for |p''| <=
alpha); a capsule between two such balls with the larger ball radius plus the link radius contains
the link at every time of the interval (the same convexity argument as the body-part capsules)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.shield import panda
from services.shield.braking import PathState, ScalingLimits, advance, brake_phases, sample_knots_batch, step_phases
from services.shield.robot import Plan
from services.shield.separation import HumanSet
from services.shield.trajectory import NominalPath
from shared.capsules import segment_segment_distance
from shared.reachability import interval_covers

REPORT_BAND_M = 0.3  # status margin: exact within this distance of the verification margin
BOUND_EPS_M = 1e-6  # rounding allowance of the broad-phase bounds (m)
Tube = tuple[np.ndarray, np.ndarray, np.ndarray]  # a [K, N, 3], b [K, N, 3], r [K, N]


@dataclass(frozen=True)
class TrackedHuman:
    """A person's set as the failsafe uses it: occupancy arrays, data age now (s), growth speed."""

    set: HumanSet
    age: float
    v: float
    alt: HumanSet | None = None  # second model of the same person (worst case from step 0), see cycle()


@dataclass(frozen=True)
class CycleResult:
    plan: Plan | None  # the fastest verified candidate; None: keep the last verified plan
    level: float  # its speed level (0 when none verified)
    clearance_m: float | None  # fastest candidate's margin (exact within REPORT_BAND_M, else a lower bound)
    checked: int  # candidates verified this cycle


class Failsafe:
    """Candidate generation and interval-wise verification for one robot on one nominal path."""

    def __init__(self, path: NominalPath, lim: ScalingLimits, cycle_s: float, interval_s: float,
                 levels: tuple[float, ...], alpha: float, margin_m: float = 0.0) -> None:
        if interval_s <= 0 or cycle_s <= 0:
            raise ValueError("cycle and interval must be positive")
        self.path, self.lim, self.cycle_s, self.interval_s = path, lim, cycle_s, interval_s
        self.levels = tuple(sorted({float(x) for x in levels} | {0.0}, reverse=True))
        self.alpha, self.margin_m = alpha, margin_m

    def candidate(self, state: PathState, level: float) -> Plan:
        if level <= 0.0:  # standstill candidate: brake now (at rest: stay, nothing to verify)
            return Plan(self.path, state, brake_phases(state.sd, state.sdd, self.lim), 0.0)
        step = step_phases(state, level, self.cycle_s, self.lim)
        st = state
        for d, j in step:
            st = advance(st, d, j)
        return Plan(self.path, state, step + brake_phases(st.sd, st.sdd, self.lim), level)

    def interval_ends(self, end: float) -> np.ndarray:
        k = max(1, math.ceil(end / self.interval_s - 1e-9))
        return np.minimum(np.arange(k + 1) * self.interval_s, end)

    def robot_tubes(self, plans: list[Plan]) -> tuple[Tube, np.ndarray]:
        """Swept link capsules per interval until rest for all plans at once: a, b [C, K, L, 3],
        r [C, K, L] and the mask [C, K] of real intervals (shorter plans are padded with their
        final pose at rest). One path evaluation and one forward-kinematics call for all plans."""
        ends = [self.interval_ends(p.end) for p in plans]
        k = max(len(t) for t in ends) - 1
        t = np.stack([np.concatenate([e, np.full(k + 1 - len(e), e[-1])]) for e in ends])  # [C, K+1]
        s = sample_knots_batch([p.knots for p in plans], t)[0].ravel()
        q = self.path.evaluate(s)[0]  # [C (K+1), dof]
        pts = panda.chain_points(q).reshape(len(plans), k + 1, -1, 3)
        dt = np.diff(t, axis=1)[:, :, None]
        slack = self.alpha * dt**2 / 8.0

        def balls(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = pts[:, :, idx]
            return 0.5 * (x[:, 1:] + x[:, :-1]), 0.5 * np.linalg.norm(x[:, 1:] - x[:, :-1], axis=-1) + slack

        ca, ra = balls(panda.LINK_A)
        cb, rb = balls(panda.LINK_B)
        mask = np.arange(k)[None] < np.array([len(e) - 1 for e in ends])[:, None]
        return (ca, cb, panda.LINK_R + np.maximum(ra, rb)), mask

    def robot_tube(self, plan: Plan) -> Tube:
        """Swept link capsules per interval until rest of one plan: a, b [K, L, 3], r [K, L]."""
        (a, b, r), _ = self.robot_tubes([plan])
        return a[0], b[0], r[0]

    def human_tube(self, humans: list[TrackedHuman], k: int) -> Tube | None:
        """Human capsules for intervals 0..k-1 from now: a, b [k, N, 3], r [k, N] (N = persons x
        parts); each interval's set is the latest valid step at its start grown to its end."""
        if not humans:
            return (np.zeros((k, 1, 3)), np.zeros((k, 1, 3)), np.full((k, 1), -np.inf))  # nothing to hit
        ta = np.arange(k) * self.interval_s
        parts = []
        for h in humans:
            cov = interval_covers(h.age + ta, h.age + ta + self.interval_s, h.set.t_offsets, h.set.seg,
                                  h.set.radii, h.set.valid, h.v)
            if cov is None:
                return None
            parts.append(cov)
        seg = np.concatenate([c[0] for c in parts], axis=1)  # [k, N, 2, 3]
        return seg[:, :, 0], seg[:, :, 1], np.concatenate([c[1] for c in parts], axis=1)

    def slice_clearances(self, robot: Tube, human: Tube, starts: np.ndarray, report: np.ndarray | bool = False,
                         people: list[tuple[int, int | None]] | None = None,
                         mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Certified clearance [C, K, S] of robot tubes [C, K, L] against the S contiguous slices
        (a person's set each, starting at column ``starts``) of a human tube [>=K, N].

        A value > margin certifies that every pair of the interval and slice is farther apart than
        the margin; a value <= margin certifies that some pair is not. Per pair: the broad-phase
        lower bound |m_r - m_h| - b_r - b_h (midpoints m, bounding-ball radii b) passes it when above
        the margin; the upper bound |m_r - m_h| - r_r - r_h fails it when at or below; only pairs in
        between get the exact segment distance, and none in an (interval, slice) that already fails.
        ``report`` (per candidate, or for all): also every pair whose lower bound is below both the
        slice's smallest upper bound over its real intervals (``mask``, when given) and margin +
        ``REPORT_BAND_M`` (branch and bound), so a passing candidate reports its exact minimum over its
        real intervals when that is within the band, a lower bound beyond it.
        ``people`` (per person: main slice, alt slice or None) with the real-interval ``mask`` [C, K]:
        candidates certain to fail from the upper bounds alone (some real interval where every model
        of some person fails) get no exact distances unless reported: their verdict cannot change.
        Returns (clearances, doomed [C])."""
        k = robot[2].shape[1]
        ha, hb, hr = (x[:k] for x in human)  # [K, N, ...]
        ra, rb, rr = robot
        m = self.margin_m
        C, S = ra.shape[0], len(starts)
        rep = np.broadcast_to(np.asarray(report, dtype=bool), (C,))
        mr, mh = 0.5 * (ra + rb), 0.5 * (ha + hb)
        br = 0.5 * np.linalg.norm(rb - ra, axis=-1) + rr  # [C, K, L]
        bh = 0.5 * np.linalg.norm(hb - ha, axis=-1) + hr  # [K, N]
        # midpoint distances of every pair [C, K, L, N] through one batched product; the rounding of
        # |x|^2 + |y|^2 - 2 x.y is covered by BOUND_EPS_M (lower bounds lowered, upper bounds raised)
        d2 = (mr * mr).sum(-1)[..., None] + (mh * mh).sum(-1)[None, :, None] - 2.0 * np.matmul(mr, np.swapaxes(mh, -1, -2))
        dm = np.sqrt(np.maximum(d2, 0.0))
        lb = dm - br[..., None] - bh[None, :, None] - BOUND_EPS_M
        ub = dm - rr[..., None] - hr[None, :, None] + BOUND_EPS_M
        sid = np.repeat(np.arange(S), np.diff(np.append(starts, lb.shape[-1])))  # slice of each column

        def per_slice(x: np.ndarray, reduce: np.ufunc) -> np.ndarray:  # [C, K, L, N] -> [C, K, S]
            return reduce.reduceat(reduce.reduce(x, axis=2), starts, axis=2)

        fail = ub <= m  # this pair certainly fails (so does its slice in that interval)
        slice_fail = per_slice(fail, np.logical_or)
        doomed = np.zeros(C, dtype=bool)
        if people is not None and mask is not None:
            pf = np.stack([slice_fail[..., a] if b is None else slice_fail[..., a] & slice_fail[..., b]
                           for a, b in people], axis=-1)
            doomed = (pf.any(axis=-1) & mask).any(axis=1)
        need = lb <= m
        if rep.any():  # branch and bound: pairs that may attain the reported candidate's minimum
            close = lb <= np.where(rep, m + REPORT_BAND_M, m)[:, None, None, None]
            real = close if mask is None else close & mask[:, :, None, None]  # padded intervals do not count
            cut = np.minimum(per_slice(np.where(real, ub, np.inf), np.minimum).min(axis=1), m + REPORT_BAND_M)
            need |= rep[:, None, None, None] & close & (lb <= cut[:, sid][:, None, None, :])
        need &= ~fail & ~slice_fail[:, :, None, sid] & (~doomed | rep)[:, None, None, None]
        val = np.where(fail, ub, lb)  # bounds; exact distances where needed
        e = np.nonzero(need)
        if e[0].size:
            ci, ki, li, ni = e
            d = segment_segment_distance(ra[ci, ki, li], rb[ci, ki, li], ha[ki, ni], hb[ki, ni])
            val[e] = d - rr[ci, ki, li] - hr[ki, ni]
        # in a failing slice only failing pairs count (their upper bounds)
        out = per_slice(val, np.minimum)
        worst_fail = per_slice(np.where(fail, ub, np.inf), np.minimum)
        return np.where(slice_fail, worst_fail, out), doomed

    def clearances(self, robot: Tube, human: Tube, report: bool = False) -> np.ndarray:
        """Certified per-interval clearance [C, K] against one human tube (one slice), see
        :meth:`slice_clearances`."""
        return self.slice_clearances(robot, human, np.array([0]), report)[0][:, :, 0]

    def _human_slices(self, humans: list[TrackedHuman], k: int) -> tuple[Tube, np.ndarray, list[tuple[int, int | None]]] | None:
        """All persons' tubes (main and, where given, second model) side by side: the tube, slice
        starts, and per person (main slice, alt slice or None). None when a person has no valid set."""
        tubes: list[Tube] = []
        people: list[tuple[int, int | None]] = []
        for h in humans:
            main = self.human_tube([h], k)
            alt = None if h.alt is None else self.human_tube([TrackedHuman(h.alt, h.age, h.v)], k)
            if main is None:
                main, alt = alt, None
            if main is None:
                return None
            people.append((len(tubes), None if alt is None else len(tubes) + 1))
            tubes += [main] if alt is None else [main, alt]
        starts = np.cumsum([0] + [t[2].shape[1] for t in tubes[:-1]])
        tube = tuple(np.concatenate([t[i] for t in tubes], axis=1) for i in range(3))
        return tube, starts, people  # type: ignore[return-value]

    def _verify(self, plans: list[Plan], humans: list[TrackedHuman], report_first: bool) -> tuple[np.ndarray, np.ndarray] | None:
        """(passed [C], smallest certified clearance [C]) of moving plans, in one batch: every
        candidate, interval, person and model in one array pass. Candidates already certain to fail
        (some real interval where every model of some person certainly fails) get no exact
        distances: their verdict cannot change. None when some person has no valid set."""
        robot, mask = self.robot_tubes(plans)
        hs = self._human_slices(humans, mask.shape[1])
        if hs is None:
            return None
        tube, starts, people = hs
        report = np.zeros(len(plans), dtype=bool)
        report[0] = report_first
        c, doomed = self.slice_clearances(robot, tube, starts, report, people, mask)
        per = np.stack([c[..., a] if b is None else np.maximum(c[..., a], c[..., b]) for a, b in people], axis=-1)
        worst = np.where(mask, per.min(axis=-1), np.inf)
        return (worst > self.margin_m).all(axis=1) & ~doomed, worst.min(axis=1)

    def cycle(self, state: PathState, humans: list[TrackedHuman], max_level: float = 1.0) -> CycleResult:
        """Fastest verified candidate with level <= max_level (or none).

        All candidates are verified in one batch (fixed cost per cycle, no second pass when the
        fastest fails), with the fastest one's exact margin for the status. A person with a second
        model (``alt``) is missed if the robot misses *either* model in an interval (SaRA's rule for
        several human models): the person is inside both sets unless one of them fails, so a miss
        fails only with P(outside A) + P(outside B)."""
        plans = [self.candidate(state, lv) for lv in self.levels if lv <= max_level + 1e-12]
        moving = [p for p in plans if p.end > 0.0]
        if not moving or plans[0].end <= 0.0:  # at rest and staying: nothing can be hit by motion
            return CycleResult(plans[0], plans[0].target, None, 1)
        if not humans:
            return CycleResult(moving[0], moving[0].target, None, 1)
        out = self._verify(moving, humans, True)
        if out is None:
            return CycleResult(None, 0.0, None, 0)
        passed, worst = out
        clearance = float(worst[0]) if np.isfinite(worst[0]) else None
        for i in np.nonzero(passed)[0][:1]:
            return CycleResult(moving[i], moving[i].target, clearance, len(moving))
        at_rest = [p for p in plans if p.end <= 0.0]
        if at_rest:  # already at rest: the standstill candidate is verified by definition
            return CycleResult(at_rest[0], 0.0, clearance, len(plans))
        return CycleResult(None, 0.0, clearance, len(moving))
