"""The shield's fixed-rate loop: read inputs, decide, publish command (every cycle) and status.

Monotonic scheduling (cycle n starts at t0 + n * period; a late cycle is counted and the schedule
skips ahead, never bursts). The command is valid for ``command_validity_s``: an executor that stops
hearing from the shield must brake on its own."""
from __future__ import annotations

import time

import numpy as np

from services.shield.config import ShieldSettings
from services.shield.decision import Verdict, decide
from services.shield.inputs import OccupancyInbox
from services.shield.ssm import protective_separation_distance
from services.shield.workspace import RobotCapsules, parse_workspace
from shared import keys
from shared.codec import encode
from shared.liveliness import AliveWatcher
from shared.messages import Occupancy, ShieldCommand, ShieldStatus
from shared.metrics import CycleTimer
from shared.service import ServiceContext
from shared.zenoh_session import safety_publisher

OVERRIDE = {"STOP": 0.0, "CONTINUE": 1.0}
EMPTY_T = np.zeros(0)
EMPTY_Q = np.zeros((0, 0))


def robot_capsules(cfg: ShieldSettings) -> RobotCapsules:
    return parse_workspace(cfg.workspace)


def sp_iso(cfg: ShieldSettings) -> float:
    return protective_separation_distance(
        cfg.v_human, cfg.reaction_time_s, cfg.stopping_time_s, cfg.sp_robot_speed_mps,
        cfg.sp_stopping_distance_m, cfg.sp_intrusion_m, cfg.sp_sensing_uncertainty_m, cfg.sp_robot_uncertainty_m)


def make_command(cfg: ShieldSettings, seq: int, now: float, v: Verdict) -> ShieldCommand:
    return ShieldCommand(
        seq=seq, stamp=now, robot=cfg.robot, state=v.state,
        speed_override=OVERRIDE.get(v.state, cfg.slow_override), reason=v.text, data_stamp=v.data_stamp,
        valid_until=now + cfg.command_validity_s, plan_t=EMPTY_T, plan_q=EMPTY_Q)


def make_status(cfg: ShieldSettings, seq: int, now: float, v: Verdict, robot: RobotCapsules, timer: CycleTimer,
                counters: dict[str, int], humans: list[str], sp: float) -> ShieldStatus:
    p50, p99 = timer.percentiles_ms()
    return ShieldStatus(
        seq=seq, stamp=now, robot=cfg.robot, state=v.state, reason=v.text, data_age_s=v.data_age_s,
        min_separation_m=v.clearance_m, sp_iso_m=sp, link_a=robot.a, link_b=robot.b, link_r=robot.r,
        cycle_ms_p50=p50, cycle_ms_p99=p99, counters=counters, humans=humans)


def run(ctx: ServiceContext[ShieldSettings]) -> None:
    cfg, log, counters = ctx.settings, ctx.log, ctx.counters
    robot = robot_capsules(cfg)
    sp = sp_iso(cfg)
    inbox = OccupancyInbox(ctx.session, keys.ALL_OCCUPANCY, Occupancy, counters,
                           max_age_s=cfg.max_data_age_s, name="occupancy", logger=log)
    alive = AliveWatcher(ctx.session)
    pub_cmd = safety_publisher(ctx.session, keys.shield_command(cfg.robot))
    pub_status = safety_publisher(ctx.session, keys.shield_status(cfg.robot))
    timer = CycleTimer(cfg.cycle_s)
    log.info("shield %s: %d robot capsules, cycle %.1f ms, v_human %.2f m/s, window T_r+T_s %.3f s, S_p %.3f m",
             cfg.robot, robot.r.shape[0], cfg.cycle_s * 1e3, cfg.v_human,
             cfg.reaction_time_s + cfg.stopping_time_s, sp)
    t0 = time.monotonic()
    n = 0
    last_state = ""
    try:
        while not ctx.stop.is_set():
            start = time.monotonic()
            now = time.time()
            verdict, per_human = decide(inbox.streams(), now, start, alive.service_alive(cfg.producer_service), robot, cfg)
            pub_cmd.put(encode(make_command(cfg, n, now, verdict)))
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
                pub_status.put(encode(make_status(cfg, n, now, verdict, robot, timer, snap,
                                                  sorted({v.human for v in per_human}), sp)))
                counters.inc("published.status")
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
        # Leaving: tell the executor to stop now rather than when the last command expires.
        now = time.time()
        pub_cmd.put(encode(make_command(cfg, n + 1, now, Verdict("STOP", "shutdown", "shield stopping"))))
        p50, p99 = timer.percentiles_ms()
        log.info("cycle p50 %.3f ms p99 %.3f ms, overruns %d", p50, p99, timer.overruns)
        inbox.undeclare()
        alive.undeclare()
        pub_cmd.undeclare()
        pub_status.undeclare()
