"""Path time scaling under jerk limits: one cycle toward a target path velocity, and the braking model
(time-optimal stop of the path velocity sdot to rest along the current path).

A profile is a list of constant-jerk phases (duration s, jerk 1/s^3) acting on the path state
(s, sdot, sddot) with |sddot| <= A and |sdddot| <= J. A and J come from the joint limits
(:func:`scaling_limits`), so every profile here keeps every joint within its v / a / jerk limits on
any nominal path whose own peaks stay within the nominal limits. Braking is time-optimal for those
A, J: jerk -J to -A (or the triangular peak), hold, jerk +J so that sdot and sddot reach 0 together."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Phase = tuple[float, float]  # (duration s, jerk)


@dataclass(frozen=True)
class PathState:
    s: float  # nominal time along the path (s)
    sd: float  # path velocity (1 = nominal speed)
    sdd: float  # path acceleration (1/s)


@dataclass(frozen=True)
class ScalingLimits:
    A: float  # max |sddot| (1/s)
    J: float  # max |sdddot| (1/s^2)


def scaling_limits(v_nom: np.ndarray, a_nom: np.ndarray, j_nom: np.ndarray,
                   a_lim: np.ndarray, j_lim: np.ndarray) -> ScalingLimits:
    """Largest A, J keeping joint limits for sdot <= 1, given nominal peaks |q'| <= v_nom,
    |q''| <= a_nom, |q'''| <= j_nom (per joint):
      qdd  = q'' sd^2 + q' sdd                      -> a_nom + v_nom A <= a_lim
      qddd = q''' sd^3 + 3 q'' sd sdd + q' sddd     -> j_nom + 3 a_nom A + v_nom J <= j_lim."""
    A = float(np.min((a_lim - a_nom) / v_nom))
    J = float(np.min((j_lim - j_nom - 3.0 * a_nom * A) / v_nom))
    if A <= 0 or J <= 0:
        raise ValueError(f"nominal limits leave no room for time scaling (A={A:.3g}, J={J:.3g})")
    return ScalingLimits(A, J)


def advance(state: PathState, dur: float, jerk: float) -> PathState:
    """Exact integration of one constant-jerk phase."""
    s, v, a = state.s, state.sd, state.sdd
    return PathState(s + v * dur + a * dur**2 / 2 + jerk * dur**3 / 6, v + a * dur + jerk * dur**2 / 2, a + jerk * dur)


def brake_phases(sd: float, sdd: float, lim: ScalingLimits) -> list[Phase]:
    """Time-optimal phases from (sd, sdd) to rest (sd = sdd = 0)."""
    A, J = lim.A, lim.J
    sd, sdd = max(sd, 0.0), min(max(sdd, -A), A)
    if sd <= 1e-12 and abs(sdd) <= 1e-12:
        return []
    if sdd < 0 and sd < sdd * sdd / (2 * J):
        # Decelerating so hard that releasing at once still stops early: jerk +J until sdot = 0.
        t = (-sdd - math.sqrt(max(sdd * sdd - 2 * J * sd, 0.0))) / J
        return [(t, J)]
    e = sd + sdd * sdd / (2 * J)  # = ap^2 / J + ap t2 (velocity budget of the three phases)
    ap = A if e >= A * A / J else math.sqrt(J * e)
    t1 = (sdd + ap) / J
    t2 = max((e - ap * ap / J) / ap, 0.0) if ap > 0 else 0.0
    t3 = ap / J
    return [(p, j) for p, j in ((t1, -J), (t2, 0.0), (t3, J)) if p > 1e-12]


def step_phases(state: PathState, target: float, dur: float, lim: ScalingLimits, substep: float = 1e-3) -> list[Phase]:
    """Constant-jerk substeps over ``dur`` steering sdot toward ``target`` without overshoot.

    reach = sdot + sddot |sddot| / (2 J) is where sdot ends if sddot is ramped to 0 at full jerk. Each
    substep (length h) takes the end acceleration a that puts reach exactly on the target,
        a |a| / (2 J) + a h / 2 + (sdot + sddot h / 2 - target) = 0   (monotone in a: one root),
    clipped to the jerk and acceleration bounds."""
    A, J = lim.A, lim.J
    phases: list[Phase] = []
    st = state
    n = max(1, round(dur / substep))
    h = dur / n
    for _ in range(n):
        c = st.sd + st.sdd * h / 2 - target
        if c <= 0:
            a = J * (-h / 2 + math.sqrt(h * h / 4 - 2 * c / J))
        else:
            a = J * (h / 2 - math.sqrt(h * h / 4 + 2 * c / J))
        lo, hi = max(-J, (-A - st.sdd) / h), min(J, (A - st.sdd) / h)
        jerk = min(max((a - st.sdd) / h, lo), hi)
        nxt = advance(st, h, jerk)
        if nxt.sd < 0:  # never drive backwards along the path: brake exactly instead
            return phases + brake_phases(st.sd, st.sdd, lim)
        phases.append((h, jerk))
        st = nxt
    return phases


Knots = tuple[np.ndarray, np.ndarray, np.ndarray]  # phase starts [P+1], states (s, sd, sdd) [P+1, 3], jerks [P+1]


def knots(state: PathState, phases: list[Phase]) -> Knots:
    """The profile's phase start times, path states there and jerks (computed once per plan)."""
    starts, states = [0.0], [state]
    for dur, jerk in phases:
        states.append(advance(states[-1], dur, jerk))
        starts.append(starts[-1] + dur)
    st = np.array([(x.s, x.sd, x.sdd) for x in states])
    if phases:  # past the end: hold the final position at rest
        st[-1, 1:] = 0.0
    return np.asarray(starts), st, np.array([j for _, j in phases] + [0.0])


def sample_knots(k: Knots, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, sdot, sddot) at times t [N] from precomputed :func:`knots`."""
    starts, st, jk = k
    t = np.asarray(t, dtype=float)
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
    return _constant_jerk(st[idx], jk[idx], t - starts[idx])


def _constant_jerk(st: np.ndarray, j: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, sdot, sddot) a time tau after knot states st [N, 3] under constant jerks j [N]."""
    s0, v0, a0 = st[:, 0], st[:, 1], st[:, 2]
    return (s0 + v0 * tau + a0 * tau**2 / 2 + j * tau**3 / 6, v0 + a0 * tau + j * tau**2 / 2, a0 + j * tau)


def sample_knots_batch(ks: list[Knots], t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, sdot, sddot) [C, M] of C profiles at their times t [C, M] (t >= 0) in one pass: the knots
    side by side, each profile's times shifted past the previous profile's (one searchsorted
    instead of C; the failsafe samples every candidate every cycle)."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 2 or t.shape[0] != len(ks):
        raise ValueError(f"t must be [C = {len(ks)}, M], got {t.shape}")
    gap = 1.0 + max(float(t.max(initial=0.0)), max(float(k[0][-1]) for k in ks))
    off = gap * np.arange(len(ks))
    starts = np.concatenate([k[0] for k in ks])
    shifted = np.concatenate([k[0] + o for k, o in zip(ks, off)])
    st = np.concatenate([k[1] for k in ks])
    jk = np.concatenate([k[2] for k in ks])
    idx = np.searchsorted(shifted, (t + off[:, None]).ravel(), side="right") - 1
    out = _constant_jerk(st[idx], jk[idx], t.ravel() - starts[idx])
    return tuple(x.reshape(t.shape) for x in out)  # type: ignore[return-value]


def sample(state: PathState, phases: list[Phase], t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, sdot, sddot) at times t [N] (s after the profile's start); at rest after the last phase."""
    return sample_knots(knots(state, phases), t)


def duration(phases: list[Phase]) -> float:
    return float(sum(d for d, _ in phases))
