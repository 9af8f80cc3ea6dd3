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
from services.shield.separation import HumanSet, interval_capsules
from services.shield.trajectory import NominalPath
from shared.capsules import segment_segment_distance

EXACT_BAND_M = 0.3  # reported margin: pairs whose broad-phase bound is this close get the exact distance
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
    clearance_m: float | None  # smallest clearance of the fastest candidate (lower bound beyond the band)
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

    def robot_tube(self, plan: Plan) -> Tube:
        """Swept link capsules per interval until rest: a, b [K, L, 3], r [K, L]."""
        t = self.interval_ends(plan.end)
        q, _ = plan.joints(t)
        p = panda.chain_points(q)  # [K+1, 10, 3]
        dt = np.diff(t)[:, None]
        slack = self.alpha * dt**2 / 8.0

        def balls(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = p[:, idx]
            return 0.5 * (x[1:] + x[:-1]), 0.5 * np.linalg.norm(x[1:] - x[:-1], axis=-1) + slack

        ca, ra = balls(panda.LINK_A)
        cb, rb = balls(panda.LINK_B)
        return ca, cb, panda.LINK_R[None] + np.maximum(ra, rb)

    def human_tube(self, humans: list[TrackedHuman], k: int) -> Tube | None:
        """Human capsules for intervals 0..k-1 from now, padded per interval: [k, N, ...]."""
        rows: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [[] for _ in range(k)]
        for h in humans:
            for i in range(k):
                caps = interval_capsules(h.set, h.age + i * self.interval_s, h.age + (i + 1) * self.interval_s, h.v)
                if caps is None:
                    return None
                rows[i].append(caps)
        if not humans:
            return (np.zeros((k, 1, 3)), np.zeros((k, 1, 3)), np.full((k, 1), -np.inf))  # nothing to hit
        cat = [tuple(np.concatenate(x, axis=0) for x in zip(*r)) for r in rows]
        n = max(c[2].shape[0] for c in cat)
        pad = [tuple(np.concatenate([x, np.repeat(x[:1], n - x.shape[0], axis=0)]) for x in c) for c in cat]
        return tuple(np.stack(x) for x in zip(*pad))  # type: ignore[return-value]

    def clearances(self, robot: Tube, human: Tube, band_m: float = 0.0, early: bool = True) -> np.ndarray:
        """Smallest clearance per interval [K] (robot tube of K intervals, human tube of >= K).

        Broad phase: |m_r - m_h| - (l_r + l_h) / 2 - r_r - r_h (midpoints m, lengths l) is a lower
        bound of each pair's clearance; the exact segment distance is computed only for pairs whose
        bound is within ``band_m`` of the margin, the rest report their bound (still a lower bound,
        so a verification decision is never made on an over-estimate). Without a band, a candidate
        refuted by an upper bound returns early: only its refuted intervals carry values then."""
        k = robot[2].shape[0]
        ha, hb, hr = (x[:k] for x in human)
        ra, rb, rr = robot
        mr, mh = 0.5 * (ra + rb), 0.5 * (ha + hb)
        lr = 0.5 * np.linalg.norm(rb - ra, axis=-1) + rr  # [K, L] bounding-ball radius
        lh = 0.5 * np.linalg.norm(hb - ha, axis=-1) + hr  # [K, N]
        dm = np.linalg.norm(mr[:, :, None] - mh[:, None], axis=-1)
        if band_m <= 0.0 and early:
            # Upper bound (midpoint distance minus radii): a pair already at or below the margin
            # decides the candidate without exact distances. Report it as the interval's value.
            ub = dm - rr[:, :, None] - hr[:, None]
            hit = (ub <= self.margin_m).any(axis=(1, 2))
            if hit.any():
                return np.where(hit, ub.min(axis=(1, 2)), np.inf)
        c = dm - lr[:, :, None] - lh[:, None]
        near = np.nonzero(c <= self.margin_m + band_m)
        if near[0].size:
            i, l, n = near
            d = segment_segment_distance(ra[i, l], rb[i, l], ha[i, n], hb[i, n])
            c[near] = d - rr[i, l] - hr[i, n]
        return c.min(axis=(1, 2))

    def cycle(self, state: PathState, humans: list[TrackedHuman], max_level: float = 1.0) -> CycleResult:
        """Fastest verified candidate with level <= max_level (or none).

        A person with a second model (``alt``) is missed if the robot misses *either* model in an
        interval (SaRA's rule for several human models): the person is inside both sets unless one
        of them fails, so a miss fails only with P(outside A) + P(outside B)."""
        plans = [self.candidate(state, lv) for lv in self.levels if lv <= max_level + 1e-12]
        k_max = max(len(self.interval_ends(p.end)) - 1 for p in plans)
        groups: list[tuple[Tube, Tube | None]] = []
        if any(h.alt is not None for h in humans):
            for h in humans:
                main = self.human_tube([h], k_max)
                alt = None if h.alt is None else self.human_tube([TrackedHuman(h.alt, h.age, h.v)], k_max)
                if main is None and alt is None:
                    return CycleResult(None, 0.0, None, 0)
                groups.append((main, alt) if main is not None else (alt, None))  # type: ignore[arg-type]
        else:
            tube = self.human_tube(humans, k_max)
            if tube is None:
                return CycleResult(None, 0.0, None, 0)
            groups.append((tube, None))
        clearance = None
        for n, plan in enumerate(plans, start=1):
            if plan.end <= 0.0:  # already at rest and staying there: nothing can be hit by motion
                return CycleResult(plan, plan.target, clearance, n)
            robot = self.robot_tube(plan)
            band = EXACT_BAND_M if n == 1 else 0.0
            worst: np.ndarray | None = None
            for main, alt in groups:
                if alt is None:
                    c = self.clearances(robot, main, band)
                else:
                    c = np.maximum(self.clearances(robot, main, band, early=False),
                                   self.clearances(robot, alt, band, early=False))
                worst = c if worst is None else np.minimum(worst, c)
                if n > 1 and (c <= self.margin_m).any():
                    break  # refuted by this person; the others cannot save it
            assert worst is not None
            if n == 1:  # reported margin: the fastest candidate's (exact within the band)
                clearance = float(worst.min()) if np.isfinite(worst.min()) else None
            if (worst > self.margin_m).all():
                return CycleResult(plan, plan.target, clearance, n)
        return CycleResult(None, 0.0, clearance, len(plans))
