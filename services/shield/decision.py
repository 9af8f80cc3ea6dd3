"""The speed-and-separation decision of one cycle (pure: no Zenoh, no clock; tests call it directly).

Per person: the occupancy is checked for trust first (rejected newest message, future stamp,
watchdog, stale, OOD without fallback sets), then the set-based clearance (robot base frame: the sets are
moved there from the world, ``robot_base``) is computed over the window
[age, age + T_r + T_s] after the capture stamp: if the shield commands STOP now, the robot is at
rest T_r + T_s later, so the person's reachable set over that whole window must miss the robot.
clearance <= stop_distance -> STOP, <= slow_distance -> SLOW, else CONTINUE. OOD / fallback sets are
sound (ISO 13855 growth from the last valid pose) and are used, but never give CONTINUE. The cell's
state is the worst over persons; a lost producer is STOP; no occupancy at all is STOP too, unless the
producer's fresh roster says the cameras saw nobody (:func:`cell_empty`): then the robot may run at full
speed. A person that fresh roster names without an occupancy here is STOP, and so is a cell one of whose
cameras that roster calls blind (:func:`roster_verdicts`), or whose producer's rosters stopped being
trusted (:func:`roster_trust`)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from services.shield.braking import PathState
from services.shield.config import ShieldSettings
from services.shield.failsafe import CycleResult, Failsafe, TrackedHuman
from services.shield.inputs import RosterState, StreamState
from services.shield.separation import HumanSet, min_separation
from services.shield.workspace import RobotCapsules
from shared.inbox import Received
from shared.keys import INPUT_MISSING
from shared.messages import Roster, ShieldState

SEVERITY: dict[str, int] = {"CONTINUE": 0, "SLOW": 1, "STOP": 2}


@dataclass(frozen=True)
class Verdict:
    """One person's (or the cell's) verdict. ``reason`` is a short code (the counter label), ``detail``
    the human-readable why."""

    state: ShieldState
    reason: str
    detail: str = ""
    human: str = ""
    clearance_m: float | None = None
    data_age_s: float | None = None
    data_stamp: float = 0.0

    @property
    def text(self) -> str:
        return f"{self.reason}: {self.detail}" if self.detail else self.reason


@dataclass(frozen=True)
class Trusted:
    """A person's occupancy that passed every trust check: its set, the most its data can be old now (its
    age plus the clock skew tolerated, >= 0), the growth speed to use, and the best state it allows (SLOW
    for OOD / fallback sets)."""

    human: str
    set: HumanSet
    age: float
    v: float
    cap: ShieldState
    data_stamp: float
    mode: str = "iso13855"  # the occupancy's set type


def oldest_age(now: float, stamp: float, cfg: ShieldSettings) -> float:
    """The most a capture at ``stamp`` can be old at ``now`` (s, >= 0 for any stamp the checks accept): the
    clocks may disagree by up to ``max_future_s`` either way, so a stamp 3 ms ahead is up to max_future_s - 3 ms
    old, one 40 ms behind up to 40 ms + max_future_s. Every set the shield grows starts from this age."""
    return now - stamp + cfg.max_future_s


def check_trust(s: StreamState, now: float, now_mono: float, cfg: ShieldSettings) -> Trusted | Verdict | None:
    """Trust checks of one occupancy key: a :class:`Trusted` set, a STOP :class:`Verdict` saying why
    not, or None for a key that only ever carried rejected messages long ago (``reject_hold_s``), so
    garbage on an unused key cannot stop the cell forever."""
    rec = s.rec
    if rec is None:
        if s.last_reject_mono is not None and now_mono - s.last_reject_mono <= cfg.reject_hold_s:
            return Verdict("STOP", "rejected", f"only invalid occupancy on {s.key}", s.human)
        return None
    occ = rec.msg
    age = now - occ.stamp
    base: dict[str, Any] = dict(human=s.human, data_age_s=age, data_stamp=occ.stamp)
    if s.last_reject_mono is not None and s.last_reject_mono >= rec.t_rx_mono:
        return Verdict("STOP", "rejected", f"newest occupancy on {s.key} was invalid", **base)
    if age < -cfg.max_future_s:
        return Verdict("STOP", "future_stamp", f"capture stamp {-age:.3f} s ahead of the shield clock", **base)
    # What the message says before how old it is: an untrusted message stays untrusted once it ages, so the
    # worst-case policy never grows a set from it (it grows only after 'stale' / 'watchdog').
    if INPUT_MISSING in occ.flags:
        return Verdict("STOP", "input_missing", "motion got no pose for this tick (upstream silent)", **base)
    if occ.ood and not occ.fallback:
        return Verdict("STOP", "ood", "OOD occupancy without fallback sets", **base)
    silent = now_mono - rec.t_rx_mono
    if silent > cfg.watchdog_s:
        return Verdict("STOP", "watchdog", f"no occupancy for {silent:.3f} s > {cfg.watchdog_s} s", **base)
    h = HumanSet.from_occupancy(occ, cfg.base_pose())
    oldest = oldest_age(now, occ.stamp, cfg)
    if age > cfg.max_data_age_s or oldest > h.horizon_s:
        return Verdict("STOP", "stale", f"data age {age:.3f} s (+ skew {cfg.max_future_s:.3f} s) > "
                       f"{min(cfg.max_data_age_s, h.horizon_s):.3f} s", **base)
    cap: ShieldState = "SLOW" if (occ.ood or occ.fallback) else "CONTINUE"
    return Trusted(s.human, h, oldest, max(cfg.v_human, h.v_max), cap, occ.stamp, occ.mode)


def roster_trust(roster: RosterState | None, now: float, now_mono: float,
                 cfg: ShieldSettings) -> tuple[Received[Roster] | None, str | None]:
    """(the newest roster, None) if it passes the same trust checks as an occupancy (newest not rejected,
    arrived within ``watchdog_s``, capture not ahead of the clock and at most ``max_data_age_s`` old); else
    (None, why the roster is lost), or (None, None) for a producer that never sent one (the roster-less
    operation) or sent only invalid ones more than ``reject_hold_s`` ago. A lost roster may have named
    someone without sets or a blind camera, so the people's own sets cannot run the robot meanwhile."""
    if roster is None:
        return None, None
    rejected = roster.last_reject_mono
    if roster.rec is None:
        recent = rejected is not None and now_mono - rejected <= cfg.reject_hold_s
        return None, "only invalid rosters received" if recent else None
    rec = roster.rec
    if rejected is not None and rejected >= rec.t_rx_mono:
        return None, "the newest roster was invalid"
    silent = now_mono - rec.t_rx_mono
    if silent > cfg.watchdog_s:
        return None, f"no roster for {silent:.3f} s > {cfg.watchdog_s} s"
    age = now - rec.msg.stamp
    if not -cfg.max_future_s <= age <= cfg.max_data_age_s:
        return None, f"roster of {rec.msg.stamp:.3f} is {age:.3f} s old"
    return rec, None


def trusted_roster(roster: RosterState | None, now: float, now_mono: float,
                   cfg: ShieldSettings) -> Received[Roster] | None:
    """The newest roster if trusted (:func:`roster_trust`), else None."""
    return roster_trust(roster, now, now_mono, cfg)[0]


def cell_empty(roster: RosterState | None, now: float, now_mono: float, cfg: ShieldSettings) -> bool:
    """Whether the newest trusted roster says the cameras saw nobody: it names no one and no unaccounted
    detection. An empty cell is a claim the perception makes at every capture; the lack of any occupancy
    alone is not (it is also what a silent pipeline looks like)."""
    rec = trusted_roster(roster, now, now_mono, cfg)
    return rec is not None and not rec.msg.humans and rec.msg.unaccounted == 0 and not rec.msg.blind_views


def roster_verdicts(roster: RosterState | None, streams: list[StreamState], now: float, now_mono: float,
                    cfg: ShieldSettings) -> list[Verdict]:
    """The STOP verdicts the roster adds to the people's own: every person a trusted roster names who has
    no occupancy here, and a camera it calls blind; or the roster lost (:func:`roster_trust`)."""
    rec, lost = roster_trust(roster, now, now_mono, cfg)
    if rec is None:
        return [] if lost is None else [Verdict("STOP", "roster", lost)]
    return unset_humans(rec, streams) + blind_views(rec)


def blind_views(rec: Received[Roster]) -> list[Verdict]:
    """A STOP verdict when the roster names a camera that could not see at that capture (covered, dark,
    frozen, occluded: Roster.blind_views): the perception cannot vouch for the part of the cell only that
    view covers, so neither an empty roster nor the other people's sets may run the robot."""
    if not rec.msg.blind_views:
        return []
    views = ", ".join(f"{c} ({why})" for c, why in sorted(rec.msg.blind_views.items()))
    return [Verdict("STOP", "blind_view", f"camera {views} cannot see at {rec.msg.stamp:.3f}")]


def unset_humans(rec: Received[Roster], streams: list[StreamState]) -> list[Verdict]:
    """A STOP verdict for every person the roster names who has no occupancy here (no key, or a key that
    never carried a valid message): the perception reports them, so deciding on the others alone would
    ignore someone in the cell (their sets were lost or rejected on the way). A person whose key was
    deleted after the roster arrived has left since (the next roster omits them)."""
    have = {s.human for s in streams if s.rec is not None}
    left = {s.human for s in streams if s.deleted_mono is not None and s.deleted_mono >= rec.t_rx_mono}
    return [Verdict("STOP", "unset", f"{h} is in the roster of {rec.msg.stamp:.3f} but has no occupancy", h)
            for h in rec.msg.humans if h not in have and h not in left]


def _empty_verdict(roster: RosterState, now: float) -> Verdict:
    stamp = roster.rec.msg.stamp  # type: ignore[union-attr]  # cell_empty checked it
    return Verdict("CONTINUE", "cell_empty", "the cameras see nobody", data_age_s=now - stamp, data_stamp=stamp)


def assess_stream(s: StreamState, now: float, now_mono: float, robot: RobotCapsules, cfg: ShieldSettings) -> Verdict | None:
    """Phase-1 verdict for one key: trust checks, then the clearance over [age, age + T_r + T_s]
    against the static robot envelope."""
    t = check_trust(s, now, now_mono, cfg)
    if not isinstance(t, Trusted):
        return t
    base: dict[str, Any] = dict(human=t.human, data_age_s=now - t.data_stamp, data_stamp=t.data_stamp)
    sep = min_separation(t.set, robot, t.age, t.age + cfg.reaction_time_s + cfg.stopping_time_s, t.v)
    if sep is None or not math.isfinite(sep.clearance):
        return Verdict("STOP", "invalid", "no valid occupancy step covers the current time" if sep is None else
                       f"clearance {sep.clearance} ({sep.part} - link {sep.link})", **base)
    where = f"clearance {sep.clearance:.3f} m ({sep.part} - link {sep.link})"
    if sep.clearance <= cfg.stop_distance_m:
        return Verdict("STOP", "near", where, clearance_m=sep.clearance, **base)
    if sep.clearance <= cfg.slow_distance_m:
        return Verdict("SLOW", "approach", where, clearance_m=sep.clearance, **base)
    if t.cap == "SLOW":
        return Verdict("SLOW", "fallback_sets", f"OOD/fallback occupancy; {where}", clearance_m=sep.clearance, **base)
    return Verdict("CONTINUE", "clear", where, clearance_m=sep.clearance, **base)


def decide(streams: list[StreamState], now: float, now_mono: float, producer_alive: bool,
           robot: RobotCapsules, cfg: ShieldSettings, roster: RosterState | None = None) -> tuple[Verdict, list[Verdict]]:
    """The cell's verdict (worst person; STOP without data or producer, CONTINUE for a cell the roster
    says is empty) and each person's verdict."""
    verdicts = [v for v in (assess_stream(s, now, now_mono, robot, cfg) for s in streams) if v is not None]
    verdicts += roster_verdicts(roster, streams, now, now_mono, cfg)
    clearances = [v.clearance_m for v in verdicts if v.clearance_m is not None]
    ages = [v.data_age_s for v in verdicts if v.data_age_s is not None]
    summary: dict[str, Any] = dict(clearance_m=min(clearances) if clearances else None,
                                   data_age_s=max(ages) if ages else None,
                                   data_stamp=min((v.data_stamp for v in verdicts if v.data_stamp), default=0.0))
    producer_ok = producer_alive or not cfg.require_producer
    if not verdicts:
        if producer_ok and cell_empty(roster, now, now_mono, cfg):
            return _empty_verdict(roster, now), verdicts  # type: ignore[arg-type]
        return Verdict("STOP", "no_data", "no occupancy received", **summary), verdicts
    if not producer_ok:
        return Verdict("STOP", "producer_lost", f"no '{cfg.producer_service}' liveliness token", **summary), verdicts
    # Worst state first; among equals a trust failure (no clearance) before the smallest clearance.
    worst = max(verdicts, key=lambda v: (SEVERITY[v.state], v.clearance_m is None, -(v.clearance_m or 0.0)))
    return Verdict(worst.state, worst.reason, worst.detail, worst.human, **summary), verdicts


# Trust failures after which the last accepted message is still a valid pose to grow from.
WORST_CASE_REASONS = frozenset({"stale", "watchdog", "rejected", "producer_lost"})


def decide_verified(streams: list[StreamState], now: float, now_mono: float, producer_alive: bool,
                    failsafe: Failsafe, state: PathState, cfg: ShieldSettings,
                    roster: RosterState | None = None) -> tuple[Verdict, CycleResult | None]:
    """Issue-7 cycle: trust checks, then the failsafe candidates verified against the trusted sets.

    ``degraded_policy='stop'`` (default): any trust failure -> STOP on the last verified plan (no new
    plan; its tail brakes). ``'worst_case'``: a failed person whose last accepted message is a valid
    pose is replaced by the worst-case set growing at v from that pose, and the cell is capped at
    SLOW; failures without such a pose still STOP. A lost producer is a trust failure of everyone.
    Result plan None means: keep executing the last verified plan."""
    trusted: list[Trusted] = []
    failures: list[Verdict] = []
    unreplaced: list[Verdict] = []  # failures no worst-case set stands in for
    ages: list[float] = []
    for s in streams:
        t = check_trust(s, now, now_mono, cfg)
        if t is None:
            continue
        if isinstance(t, Trusted) and cfg.require_producer and not producer_alive:
            t = Verdict("STOP", "producer_lost", f"no '{cfg.producer_service}' liveliness token",
                        t.human, data_age_s=now - t.data_stamp, data_stamp=t.data_stamp)
        if isinstance(t, Trusted):
            trusted.append(t)
            ages.append(now - t.data_stamp)
            continue
        failures.append(t)
        if t.data_age_s is not None:
            ages.append(t.data_age_s)
        if cfg.degraded_policy == "worst_case" and t.reason in WORST_CASE_REASONS and s.rec is not None:
            h = HumanSet.from_occupancy(s.rec.msg, cfg.base_pose()).worst_case()
            trusted.append(Trusted(t.human, h, max(oldest_age(now, h.stamp, cfg), 0.0), max(cfg.v_human, h.v_max),
                                   "SLOW", h.stamp))
        else:  # e.g. a key that only ever carried rejected messages: no pose to grow from
            unreplaced.append(t)
    roster_stops = roster_verdicts(roster, streams, now, now_mono, cfg)
    failures += roster_stops
    unreplaced += roster_stops
    summary: dict[str, Any] = dict(data_age_s=max(ages) if ages else None,
                                   data_stamp=min((t.data_stamp for t in trusted), default=0.0))
    if not trusted and not failures:
        if (producer_alive or not cfg.require_producer) and cell_empty(roster, now, now_mono, cfg):
            res = failsafe.cycle(state, [], max_level=1.0)  # nobody to verify against: the fastest candidate
            if res.plan is not None and res.level >= 1.0:
                return _empty_verdict(roster, now), res  # type: ignore[arg-type]
            return plan_verdict(res, "CONTINUE", summary), res  # speed_levels without 1: at most SLOW
        return Verdict("STOP", "no_data", "no occupancy received", **summary), None
    if failures and (cfg.degraded_policy == "stop" or not trusted or unreplaced):
        f = unreplaced[0] if unreplaced else failures[0]
        return Verdict("STOP", f.reason, f.detail + "; braking on the last verified plan", f.human, **summary), None
    cap = "SLOW" if failures or any(t.cap == "SLOW" for t in trusted) else "CONTINUE"
    humans = [TrackedHuman(t.set, t.age + cfg.transport_s, t.v,
                           t.set.worst_case() if cfg.either_model and t.mode == "conformal" else None)
              for t in trusted]
    res = failsafe.cycle(state, humans, max_level=1.0 if cap == "CONTINUE" else cfg.slow_override)
    return plan_verdict(res, cap, summary), res


def plan_verdict(res: CycleResult, cap: str, summary: dict[str, Any]) -> Verdict:
    """The verdict a failsafe cycle's result allows: CONTINUE only for a verified full-speed plan."""
    v: dict[str, Any] = dict(clearance_m=res.clearance_m, **summary)
    if res.plan is None:
        if res.checked == 0:
            return Verdict("STOP", "invalid", "no valid occupancy step covers the plan; braking on the last verified plan", **v)
        return Verdict("STOP", "unverified", "no candidate verified; braking on the last verified plan", **v)
    if res.level >= 1.0:
        return Verdict("CONTINUE", "verified", "full speed verified to standstill", **v)
    if res.level > 0.0:
        why = "fallback sets" if cap == "SLOW" else "faster candidates not verified"
        return Verdict("SLOW", "verified_slow", f"speed {res.level:.2f} verified ({why})", **v)
    return Verdict("STOP", "braking", "braking plan verified", **v)
