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
from services.shield.braking import PathState, ScalingLimits, advance, brake_phases, step_phases
from services.shield.robot import Plan
from services.shield.separation import HumanSet
from services.shield.trajectory import NominalPath
from shared.capsules import segment_segment_distance
from shared.reachability import interval_covers

REPORT_BAND_M = 0.3  # status margin: exact within this distance of the verification margin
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
        r [C, K, L] and the mask [C, K] of real intervals (shorter plans are padded)."""
        ends = [self.interval_ends(p.end) for p in plans]
        k = max(len(t) for t in ends) - 1
        t = np.stack([np.concatenate([e, np.full(k + 1 - len(e), e[-1])]) for e in ends])  # [C, K+1]
        q = np.concatenate([p.joints(ti)[0] for p, ti in zip(plans, t)])  # [C (K+1), dof]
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

    def clearances(self, robot: Tube, human: Tube, report: bool = False) -> np.ndarray:
        """Certified per-interval clearance [C, K] of robot tubes [C, K, L] against a human tube [>=K, N].

        A value > margin certifies that every pair of the interval is farther apart than the
        margin; a value <= margin certifies that some pair is not. Per pair: the broad-phase lower
        bound |m_r - m_h| - b_r - b_h (midpoints m, bounding-ball radii b) passes it when above the
        margin; the upper bound |m_r - m_h| - r_r - r_h fails it when at or below; only pairs in
        between get the exact segment distance. ``report``: also every pair whose lower bound is
        below both the candidate's smallest upper bound and margin + ``REPORT_BAND_M`` (branch and
        bound), so a passing candidate reports its exact minimum when that is within the band, a
        lower bound beyond it. A failing interval reports its failing pairs' smallest upper bound."""
        k = robot[2].shape[1]
        ha, hb, hr = (x[None, :k] for x in human)  # [1, K, N, ...]
        ra, rb, rr = robot
        mr, mh = 0.5 * (ra + rb), 0.5 * (ha + hb)
        br = 0.5 * np.linalg.norm(rb - ra, axis=-1) + rr  # [C, K, L]
        bh = 0.5 * np.linalg.norm(hb - ha, axis=-1) + hr  # [1, K, N]
        dm = np.linalg.norm(mr[:, :, :, None] - mh[:, :, None], axis=-1)  # [C, K, L, N]
        lb = dm - br[..., None] - bh[:, :, None]
        ub = dm - rr[..., None] - hr[:, :, None]
        fail = ub <= self.margin_m
        interval_fail = fail.any(axis=(2, 3))  # [C, K]
        c = lb.copy()
        need = lb <= self.margin_m
        if report:
            cut = np.minimum(ub.min(axis=(1, 2, 3)), self.margin_m + REPORT_BAND_M)
            need |= lb <= cut[:, None, None, None]
        idx = np.nonzero(need & ~fail & ~interval_fail[:, :, None, None])
        if idx[0].size:
            ci, ki, li, ni = idx
            d = segment_segment_distance(ra[ci, ki, li], rb[ci, ki, li], ha[0, ki, ni], hb[0, ki, ni])
            c[idx] = d - rr[ci, ki, li] - hr[0, ki, ni]
        out = c.min(axis=(2, 3))
        return np.where(interval_fail, np.where(fail, ub, np.inf).min(axis=(2, 3)), out)

    def _groups(self, humans: list[TrackedHuman], k: int) -> list[tuple[Tube, Tube | None]] | None:
        """Human tubes for k intervals: one (all persons) or, with second models, (main, alt) per person."""
        if not any(h.alt is not None for h in humans):
            tube = self.human_tube(humans, k)
            return None if tube is None else [(tube, None)]
        groups: list[tuple[Tube, Tube | None]] = []
        for h in humans:
            main = self.human_tube([h], k)
            alt = None if h.alt is None else self.human_tube([TrackedHuman(h.alt, h.age, h.v)], k)
            if main is None and alt is None:
                return None
            groups.append((main, alt) if main is not None else (alt, None))  # type: ignore[arg-type]
        return groups

    def _verify(self, plans: list[Plan], groups: list[tuple[Tube, Tube | None]], report: bool) -> tuple[np.ndarray, np.ndarray]:
        """(passed [C], smallest certified clearance [C]) of moving plans, in one batch."""
        robot, mask = self.robot_tubes(plans)
        worst = np.full(mask.shape, np.inf)
        for main, alt in groups:
            c = self.clearances(robot, main, report)
            if alt is not None:
                c = np.maximum(c, self.clearances(robot, alt, report))
            worst = np.minimum(worst, c)
        worst = np.where(mask, worst, np.inf)
        return (worst > self.margin_m).all(axis=1), worst.min(axis=1)

    def cycle(self, state: PathState, humans: list[TrackedHuman], max_level: float = 1.0) -> CycleResult:
        """Fastest verified candidate with level <= max_level (or none).

        The fastest candidate is verified alone first (usually enough when people are far), with
        its exact margin for the status; the slower ones in one batch only if it fails. A person with a second model (``alt``) is missed if the robot
        misses *either* model in an interval (SaRA's rule for several human models): the person is
        inside both sets unless one of them fails, so a miss fails only with P(outside A) +
        P(outside B)."""
        plans = [self.candidate(state, lv) for lv in self.levels if lv <= max_level + 1e-12]
        moving = [p for p in plans if p.end > 0.0]
        if not moving or plans[0].end <= 0.0:  # at rest and staying: nothing can be hit by motion
            return CycleResult(plans[0], plans[0].target, None, 1)
        k_max = max(len(self.interval_ends(p.end)) - 1 for p in moving)
        groups = self._groups(humans, k_max)
        if groups is None:
            return CycleResult(None, 0.0, None, 0)
        first = self._verify(moving[:1], groups, True)
        clearance = float(first[1][0]) if np.isfinite(first[1][0]) else None
        if first[0][0]:
            return CycleResult(moving[0], moving[0].target, clearance, 1)
        if len(moving) > 1:
            rest = self._verify(moving[1:], groups, False)
            for i in np.nonzero(rest[0])[0][:1]:
                return CycleResult(moving[1 + i], moving[1 + i].target, clearance, len(moving))
        at_rest = [p for p in plans if p.end <= 0.0]
        if at_rest:  # already at rest: the standstill candidate is verified by definition
            return CycleResult(at_rest[0], 0.0, clearance, len(plans))
        return CycleResult(None, 0.0, clearance, len(moving))
