"""The shield's fixed-rate loop: read inputs, decide, publish command (every cycle) and status.

Monotonic scheduling (cycle n starts at t0 + n * period; a late cycle is counted and the schedule
skips ahead, never bursts). The command is valid for ``command_validity_s``: an executor that stops
hearing from the shield must brake on its own."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from services.shield import panda
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.decision import Verdict, decide, decide_verified
from services.shield.inputs import OccupancyInbox, RosterInbox, RosterState, StreamState
from services.shield.robot import RobotInterface, SimulatedRobot
from services.shield.ssm import protective_separation_distance
from services.shield.workspace import RobotCapsules, parse_workspace
from shared import keys
from shared.codec import encode
from shared.liveliness import AliveWatcher
from shared.messages import Occupancy, Roster, ShieldCommand, ShieldStatus
from shared.metrics import CycleTimer
from shared.service import ServiceContext
from shared.zenoh_session import safety_publisher

OVERRIDE = {"STOP": 0.0, "CONTINUE": 1.0}
EMPTY_T = np.zeros(0)
EMPTY_Q = np.zeros((0, 0))


@dataclass
class Tick:
    """What one cycle decided: verdict, speed override, the plan to send, the robot's capsules now."""

    verdict: Verdict
    override: float
    plan_t: np.ndarray
    plan_q: np.ndarray
    capsules: RobotCapsules
    checked: int = 0
    sp_m: float | None = None  # ISO/TS 15066 S_p for the robot's current speed (None: configured)


class WorkspaceMode:
    """Foundation shield: static capsule envelope, SSM clearance over [age, age + T_r + T_s]."""

    def __init__(self, cfg: ShieldSettings) -> None:
        self.cfg = cfg
        self.robot = parse_workspace(cfg.workspace)

    def tick(self, streams: list[StreamState], now: float, mono: float, alive: bool, dt: float,
             roster: RosterState | None = None) -> Tick:
        v, _ = decide(streams, now, mono, alive, self.robot, self.cfg, roster)
        return Tick(v, OVERRIDE.get(v.state, self.cfg.slow_override), EMPTY_T, EMPTY_Q, self.robot)


class PandaMode:
    """Issue-7 shield: the simulated Panda executes the fastest verified plan (failsafe cycle)."""

    def __init__(self, cfg: ShieldSettings, robot: RobotInterface | None = None) -> None:
        self.cfg = cfg
        self.cell = build_cell(cfg)
        self.robot: RobotInterface = robot or SimulatedRobot(self.cell.path)

    def tick(self, streams: list[StreamState], now: float, mono: float, alive: bool, dt: float,
             roster: RosterState | None = None) -> Tick:
        self.robot.step(dt)
        verdict, res = decide_verified(streams, now, mono, alive, self.cell.failsafe, self.robot.path_state(), self.cfg,
                                       roster)
        if res is not None and res.plan is not None:
            self.robot.execute(res.plan)
        override = res.level if res is not None and res.plan is not None else 0.0
        plan, t_now = self.robot.plan, self.robot.t
        rest = max(plan.end - t_now, 0.0)
        # samples every plan_sample_s, the exact end, and one more at rest (the plan holds there)
        h = self.cfg.plan_sample_s
        rel = np.concatenate([np.arange(0.0, rest, h), [rest, rest + h]])
        q, _ = plan.joints(t_now + rel)
        qc, _ = self.robot.joints()
        a, b, r = panda.link_capsules(qc[None])
        # S_p with the robot's actual fastest point speed and the plan's remaining time to rest
        pts = panda.chain_points(plan.joints(t_now + np.array([0.0, 1e-3]))[0])
        v_r = float(np.linalg.norm(pts[1] - pts[0], axis=-1).max() / 1e-3)
        sp = protective_separation_distance(
            self.cfg.v_human, self.cfg.reaction_time_s, rest, v_r, self.cfg.sp_stopping_distance_m,
            self.cfg.sp_intrusion_m, self.cfg.sp_sensing_uncertainty_m, self.cfg.sp_robot_uncertainty_m)
        return Tick(verdict, override, rel, q, RobotCapsules(a[0], b[0], r), res.checked if res else 0, sp)


def make_mode(cfg: ShieldSettings) -> WorkspaceMode | PandaMode:
    return PandaMode(cfg) if cfg.robot_model == "panda" else WorkspaceMode(cfg)


def sp_iso(cfg: ShieldSettings) -> float:
    return protective_separation_distance(
        cfg.v_human, cfg.reaction_time_s, cfg.stopping_time_s, cfg.sp_robot_speed_mps,
        cfg.sp_stopping_distance_m, cfg.sp_intrusion_m, cfg.sp_sensing_uncertainty_m, cfg.sp_robot_uncertainty_m)


def make_command(cfg: ShieldSettings, seq: int, now: float, tick: Tick) -> ShieldCommand:
    v = tick.verdict
    return ShieldCommand(
        seq=seq, stamp=now, robot=cfg.robot, state=v.state, speed_override=tick.override, reason=v.text,
        data_stamp=v.data_stamp, valid_until=now + cfg.command_validity_s, plan_t=tick.plan_t, plan_q=tick.plan_q)


def status_humans(streams: list[StreamState]) -> list[str]:
    """The people the status names: every key with a message, valid or not (a key only remembered for its
    DELETE is a person who left)."""
    return sorted({x.human for x in streams if x.rec is not None or x.last_reject_mono is not None})


def advisory_flags(streams: list[StreamState]) -> list[str]:
    """The advisory monitor flags (e.g. ``aci_drift``) of the current occupancy messages, for the status;
    ``input_missing`` is not advisory (the decision already treats it as missing data)."""
    return sorted({f for x in streams if x.rec is not None for f in x.rec.msg.flags if f != keys.INPUT_MISSING})


def make_status(cfg: ShieldSettings, seq: int, now: float, tick: Tick, timer: CycleTimer,
                counters: dict[str, int], humans: list[str], sp: float,
                flags: list[str] | None = None) -> ShieldStatus:
    p50, p99 = timer.percentiles_ms()
    v, robot, base = tick.verdict, tick.capsules, cfg.base_pose()
    return ShieldStatus(  # link capsules in the world frame, like the occupancy the viewers draw beside them
        seq=seq, stamp=now, robot=cfg.robot, state=v.state, reason=v.text, data_age_s=v.data_age_s,
        min_separation_m=v.clearance_m, sp_iso_m=sp if tick.sp_m is None else tick.sp_m,
        link_a=base.to_world(robot.a), link_b=base.to_world(robot.b), link_r=robot.r,
        cycle_ms_p50=p50, cycle_ms_p99=p99, counters=counters, humans=humans, flags=flags or [])


def run(ctx: ServiceContext[ShieldSettings]) -> None:
    cfg, log, counters = ctx.settings, ctx.log, ctx.counters
    mode = make_mode(cfg)
    sp = sp_iso(cfg)
    inbox = OccupancyInbox(ctx.session, keys.ALL_OCCUPANCY, Occupancy, counters,
                           max_age_s=cfg.max_data_age_s, name="occupancy", logger=log,
                           key_of=lambda m: keys.occupancy(m.human))
    rosters = RosterInbox(ctx.session, keys.OCCUPANCY_ROSTER, Roster, counters, max_age_s=cfg.max_data_age_s,
                          name="roster", logger=log)
    alive = AliveWatcher(ctx.session)
    pub_cmd = safety_publisher(ctx.session, keys.shield_command(cfg.robot))
    pub_status = safety_publisher(ctx.session, keys.shield_status(cfg.robot))
    timer = CycleTimer(cfg.cycle_s)
    ctx.ready()
    log.info("shield %s: model %s, base at '%s' (world), cycle %.1f ms, v_human %.2f m/s, T_r+T_s %.3f s, "
             "S_p %.3f m, policy %s", cfg.robot, cfg.robot_model, cfg.robot_base, cfg.cycle_s * 1e3, cfg.v_human,
             cfg.reaction_time_s + cfg.stopping_time_s, sp, cfg.degraded_policy)
    t0 = time.monotonic()
    n = n_prev = 0
    last_state = ""
    last_tick: Tick | None = None
    try:
        while not ctx.stop.is_set():
            start = time.monotonic()
            now = time.time()
            streams = inbox.streams()
            try:
                tick = mode.tick(streams, now, start, alive.service_alive(cfg.producer_service),
                                 (n - n_prev) * cfg.cycle_s, rosters.state())
            except Exception as exc:  # a bug must not end the commands: STOP, say why, keep cycling
                if last_tick is None:
                    raise
                counters.inc("cycle.error")
                n_err = counters.get("cycle.error")
                if n_err % 100 == 1:  # the first, then every 100th (a bug repeats each cycle)
                    log.exception("cycle %d failed (STOP, braking on the last verified plan; %d so far): %s", n,
                                  n_err, exc)
                tick = Tick(Verdict("STOP", "cycle_error", f"{type(exc).__name__}; braking on the last verified plan"),
                            0.0, last_tick.plan_t, last_tick.plan_q, last_tick.capsules)
            n_prev = n
            verdict = tick.verdict
            pub_cmd.put(encode(make_command(cfg, n, now, tick)))
            counters.inc("published.command")
            counters.inc(f"state.{verdict.state}")
            if verdict.state != "CONTINUE":
                counters.inc(f"reason.{verdict.reason}")
            if verdict.state != last_state:
                log.info("state %s -> %s (%s)", last_state or "-", verdict.state, verdict.text)
                last_state = verdict.state
            if n % cfg.status_every == 0:
                snap = counters.snapshot()
                snap["cycle_overruns"] = timer.overruns
                pub_status.put(encode(make_status(cfg, n, now, tick, timer, snap,
                                                  status_humans(streams), sp, advisory_flags(streams))))
                counters.inc("published.status")
            if tick.checked:
                counters.inc("failsafe.candidates", tick.checked)
            last_tick = tick
            timer.add(time.monotonic() - start)
            n += 1
            next_t = t0 + n * cfg.cycle_s
            now_m = time.monotonic()
            if now_m > next_t:  # late: count and skip the missed slots instead of bursting
                counters.inc("late.cycle")
                n_skip = int((now_m - t0) / cfg.cycle_s) + 1
                next_t = t0 + n_skip * cfg.cycle_s
                n = max(n, n_skip)
            ctx.stop.wait(max(0.0, next_t - time.monotonic()))
    finally:
        if last_tick is not None:
            # Leaving: say STOP; the executor keeps the last verified plan, which ends at rest.
            bye = Verdict("STOP", "shutdown", "shield stopping; braking on the last verified plan")
            pub_cmd.put(encode(make_command(cfg, n + 1, time.time(), Tick(
                bye, 0.0, last_tick.plan_t, last_tick.plan_q, last_tick.capsules))))
        p50, p99 = timer.percentiles_ms()
        log.info("cycle p50 %.3f ms p99 %.3f ms, overruns %d", p50, p99, timer.overruns)
        inbox.undeclare()
        rosters.undeclare()
        alive.undeclare()
        pub_cmd.undeclare()
        pub_status.undeclare()
