"""The speed-and-separation decision of one cycle (pure: no Zenoh, no clock; tests call it directly).

Per person: the occupancy is checked for trust first (rejected newest message, future stamp,
watchdog, stale, OOD without fallback sets), then the set-based clearance is computed over the window
[age, age + T_r + T_s] after the capture stamp: if the shield commands STOP now, the robot is at
rest T_r + T_s later, so the person's reachable set over that whole window must miss the robot.
clearance <= stop_distance -> STOP, <= slow_distance -> SLOW, else CONTINUE. OOD / fallback sets are
sound (ISO 13855 growth from the last valid pose) and are used, but never give CONTINUE. The cell's
state is the worst over persons; no data at all, or a lost producer, is STOP."""
from __future__ import annotations

from dataclasses import dataclass

from services.shield.config import ShieldSettings
from services.shield.inputs import StreamState
from services.shield.separation import HumanSet, min_separation
from services.shield.workspace import RobotCapsules
from shared.messages import ShieldState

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


def assess_stream(s: StreamState, now: float, now_mono: float, robot: RobotCapsules, cfg: ShieldSettings) -> Verdict | None:
    """Verdict for one occupancy key; None for a key that only ever carried rejected messages long
    ago (``reject_hold_s``), so garbage on an unused key cannot stop the cell forever."""
    rec = s.rec
    if rec is None:
        if s.last_reject_mono is not None and now_mono - s.last_reject_mono <= cfg.reject_hold_s:
            return Verdict("STOP", "rejected", f"only invalid occupancy on {s.key}", s.human)
        return None
    occ = rec.msg
    age = now - occ.stamp
    base = dict(human=s.human, data_age_s=age, data_stamp=occ.stamp)
    if s.last_reject_mono is not None and s.last_reject_mono >= rec.t_rx_mono:
        return Verdict("STOP", "rejected", f"newest occupancy on {s.key} was invalid", **base)
    if age < -cfg.max_future_s:
        return Verdict("STOP", "future_stamp", f"capture stamp {-age:.3f} s ahead of the shield clock", **base)
    silent = now_mono - rec.t_rx_mono
    if silent > cfg.watchdog_s:
        return Verdict("STOP", "watchdog", f"no occupancy for {silent:.3f} s > {cfg.watchdog_s} s", **base)
    h = HumanSet.from_occupancy(occ)
    if age > cfg.max_data_age_s or age > h.horizon_s:
        return Verdict("STOP", "stale", f"data age {age:.3f} s > {min(cfg.max_data_age_s, h.horizon_s):.3f} s", **base)
    if occ.ood and not occ.fallback:
        return Verdict("STOP", "ood", "OOD occupancy without fallback sets", **base)
    cap: ShieldState = "SLOW" if (occ.ood or occ.fallback) else "CONTINUE"
    tau_a = max(age, 0.0)
    v = max(cfg.v_human, h.v_max)
    sep = min_separation(h, robot, tau_a, tau_a + cfg.reaction_time_s + cfg.stopping_time_s, v)
    if sep is None:
        return Verdict("STOP", "invalid", "no valid occupancy step covers the current time", **base)
    where = f"clearance {sep.clearance:.3f} m ({sep.part} - link {sep.link})"
    if sep.clearance <= cfg.stop_distance_m:
        return Verdict("STOP", "near", where, clearance_m=sep.clearance, **base)
    if sep.clearance <= cfg.slow_distance_m:
        return Verdict("SLOW", "approach", where, clearance_m=sep.clearance, **base)
    if cap == "SLOW":
        return Verdict("SLOW", "fallback_sets", f"OOD/fallback occupancy; {where}", clearance_m=sep.clearance, **base)
    return Verdict("CONTINUE", "clear", where, clearance_m=sep.clearance, **base)


def decide(streams: list[StreamState], now: float, now_mono: float, producer_alive: bool,
           robot: RobotCapsules, cfg: ShieldSettings) -> tuple[Verdict, list[Verdict]]:
    """The cell's verdict (worst person; STOP without data or producer) and each person's verdict."""
    verdicts = [v for v in (assess_stream(s, now, now_mono, robot, cfg) for s in streams) if v is not None]
    clearances = [v.clearance_m for v in verdicts if v.clearance_m is not None]
    ages = [v.data_age_s for v in verdicts if v.data_age_s is not None]
    summary = dict(clearance_m=min(clearances) if clearances else None, data_age_s=max(ages) if ages else None,
                   data_stamp=min((v.data_stamp for v in verdicts if v.data_stamp), default=0.0))
    if not verdicts:
        return Verdict("STOP", "no_data", "no occupancy received", **summary), verdicts
    if cfg.require_producer and not producer_alive:
        return Verdict("STOP", "producer_lost", f"no '{cfg.producer_service}' liveliness token", **summary), verdicts
    # Worst state first; among equals a trust failure (no clearance) before the smallest clearance.
    worst = max(verdicts, key=lambda v: (SEVERITY[v.state], v.clearance_m is None, -(v.clearance_m or 0.0)))
    return Verdict(worst.state, worst.reason, worst.detail, worst.human, **summary), verdicts
