"""Fault matrix (``make bench-faults``): kill -9 each service and the router, cut a link, hang motion
(SIGSTOP); for each, the time until the robot is stopped and the time until it may move again.

Measured from outside, as the robot executor sees the shield (deploy/probe.py, on the shield's host):
- **stopped** = the executor applies STOP: a STOP command arrived, or the newest command's
  ``valid_until`` passed with no newer command (the executor brakes on its own; this is the only
  possible observable when the shield itself or the router dies). ``stop_how`` says which.
- **time_to_stop_ms** = first STOP *command* after the fault - fault instant (the shield's data
  watchdog / liveliness decision), except for kill_shield and kill_router where no command can
  arrive: there it is the executor's expiry (``valid_until`` of the last command). Worst over
  repetitions. ``time_to_stop_executor_ms``: first stopped instant of the executor in any way
  (an expiry caused by jitter may come first).
- **back** = the faulty component is on the wire again: its liveliness token reappears (kills: the
  supervisor restarts it after ``restart_delay_s``, as compose does; router: first token seen again),
  the link is restored (cut_link), or SIGCONT (hang_motion).
- **time_to_recover_s** = first instant after *back* from which the shield lets the robot move
  (CONTINUE or SLOW, no STOP command, no command gap longer than validity + ``gap_tolerance_s``) for
  ``hold_s`` - *back* (worst over repetitions); ``time_to_recover_strict_s`` with no gap tolerance,
  ``time_to_first_move_s`` without the hold.
- **_baseline**: STOP episodes in a fault-free window first (machine load, scripted scene), the
  noise floor of these figures.
With network namespaces (root) the components sit on three hosts (router / camera+pose2d /
motion+shield); otherwise on loopback, where cut_link cannot be made and is reported as null.
By default the robot's capsule is put outside the scripted person's path and scripted OOD events are
off, so every STOP here is caused by the fault, not by geometry (``--keep-cell`` to disable)."""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import signal
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from deploy.netns import Lab, unavailable_reason
from deploy.pipeline import Deployment
from deploy.probe import Span, first_moving, first_stop, timeline, with_slack

log = logging.getLogger("bench_faults")
FAULTS = ("kill_camera", "kill_pose2d", "kill_motion", "kill_shield", "kill_router", "cut_link", "hang_motion")
RESULTS = Path(__file__).resolve().parent / "results" / "faults.json"
# The scripted person walks along +x from ~3 m to ~0.9 m from the base; this static capsule is 3 m
# behind the base (shield robot_model=workspace), so the cell itself never asks for STOP.
CLEAR_WORKSPACE = "-3.0 -3.0 0.0 -3.0 -3.0 0.9 0.25"
CLEAR_CELL_ENV = {"HRC_SHIELD_ROBOT_MODEL": "workspace", "HRC_SHIELD_WORKSPACE": CLEAR_WORKSPACE}
STOP_BOUND_MS = 100.0
RECOVER_BOUND_S = 2.0


def spans(dep: Deployment, since: float) -> list[Span]:
    """The executor's state since ``since`` (commands from 1 s earlier, so the state at ``since`` is known)."""
    return timeline(dep.select("cmd", since - 1.0), end=time.time())


def wait_moving(dep: Deployment, hold_s: float, timeout_s: float, slack_s: float) -> bool:
    """Wait until the shield has let the robot move for the last ``hold_s`` (gaps < slack: jitter)."""
    def ok() -> bool:
        now = time.time()
        sp = timeline(with_slack(dep.select("cmd", now - hold_s - 2.0), slack_s), end=now)
        if not sp or sp[-1].state == "STOP":
            return False
        last_stop_end = max((x.t1 for x in sp if x.state == "STOP"), default=sp[0].t0)
        return now - last_stop_end >= hold_s

    return bool(dep.wait_for(ok, timeout_s))


def inject(dep: Deployment, fault: str, cut_s: float, hang_s: float, return_timeout_s: float) -> dict[str, Any]:
    """Inject one fault; return the fault instant and the instant the component was back."""
    if fault.startswith("kill_"):
        name = fault[len("kill_"):]
        t_f = dep.kill(name)
        if name == "router":
            back = dep.wait_for(lambda: dep.select("alive", t_f + 0.05, lambda e: e["kind"] == "PUT"), return_timeout_s)
            t_back = back[0]["t"] if back else None
        else:
            t_back = dep.wait_for(lambda: dep.alive_put(name, t_f), return_timeout_s)
        starts = dep.select("start", t_f, lambda e: e["name"] == name)
        return {"t_fault": t_f, "t_back": t_back, "t_restart": starts[0]["t"] if starts else None}
    if fault == "cut_link":
        t_f = dep.cut("a")
        time.sleep(cut_s)
        return {"t_fault": t_f, "t_back": dep.restore("a"), "cut_s": cut_s}
    if fault == "hang_motion":
        t_f = dep.kill("motion", signal.SIGSTOP)
        time.sleep(hang_s)
        t_back = dep.record("fault", what="SIGCONT", name="motion")
        os.kill(dep.procs["motion"].pid, signal.SIGCONT)
        return {"t_fault": t_f, "t_back": t_back, "hang_s": hang_s}
    raise ValueError(f"unknown fault {fault}")


def run_fault(dep: Deployment, fault: str, ns: argparse.Namespace) -> dict[str, Any]:
    if not wait_moving(dep, ns.settle_s, ns.settle_timeout_s, ns.gap_tolerance_s):
        return {"error": f"executor never allowed to move for {ns.settle_s} s before the fault"}
    info = inject(dep, fault, ns.cut_s, ns.hang_s, ns.return_timeout_s)
    t_f, t_back = info["t_fault"], info["t_back"]
    out: dict[str, Any] = {k: v for k, v in info.items() if not k.startswith("t_")}
    stop = dep.wait_for(lambda: first_stop(spans(dep, t_f), t_f), 5.0)
    cmd_stop = dep.wait_for(lambda: dep.select("cmd", t_f, lambda c: c["state"] == "STOP")[:1], 5.0)
    executor_ms = None if stop is None else 1e3 * (stop.t0 - t_f)
    command_ms = 1e3 * (cmd_stop[0]["t"] - t_f) if cmd_stop else None
    # The shield's own STOP decision where its commands can still reach the executor; the
    # executor's expiry where they cannot (the shield or the router is dead).
    by_expiry = fault in ("kill_shield", "kill_router")
    out.update(time_to_stop_ms=executor_ms if by_expiry else command_ms, stop_by="expiry" if by_expiry else "command",
               time_to_stop_executor_ms=executor_ms, time_to_stop_command_ms=command_ms,
               executor_stop_how=None if stop is None else ("expiry" if stop.reason == "expired" else "command"),
               stop_reason=(cmd_stop[0]["reason"].split(":")[0] if cmd_stop and not by_expiry
                            else stop.reason if stop else "no STOP observed"))
    if t_back is None:
        out.update(time_to_recover_s=None, error="component not back on the wire")
        return out
    out["time_to_back_s"] = t_back - t_f
    if info.get("t_restart"):
        out["restart_after_s"] = info["t_restart"] - t_f

    def recovered(slack: float, hold: float) -> float | None:
        sp = timeline(with_slack(dep.select("cmd", t_back - 1.0), slack), end=time.time())
        return first_moving(sp, t_back, hold)

    t_rec = dep.wait_for(lambda: recovered(ns.gap_tolerance_s, ns.hold_s), ns.recover_timeout_s)
    out["time_to_recover_s"] = None if t_rec is None else max(t_rec - t_back, 0.0)
    t_strict = recovered(0.0, ns.hold_s)
    out["time_to_recover_strict_s"] = None if t_strict is None else max(t_strict - t_back, 0.0)
    t_move = recovered(0.0, 0.0)
    out["time_to_first_move_s"] = None if t_move is None else max(t_move - t_back, 0.0)
    if t_rec is not None and info.get("t_restart"):
        out["time_to_recover_from_restart_s"] = t_rec - info["t_restart"]
    log.info("%s: %s", fault, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()})
    return out


def baseline(dep: Deployment, seconds: float) -> dict[str, Any]:
    """STOPs with no fault injected (load, scripted scene): the noise floor the fault figures sit on."""
    t0 = time.time()
    time.sleep(seconds)
    sp = [x for x in spans(dep, t0) if x.t1 > t0]
    stop_s = sum(min(x.t1, t0 + seconds) - max(x.t0, t0) for x in sp if x.state == "STOP")
    episodes: dict[str, int] = {}
    prev = "CONTINUE"
    for x in sp:
        if x.state == "STOP" and prev != "STOP":
            r = x.reason.split(":")[0]
            episodes[r] = episodes.get(r, 0) + 1
        prev = x.state
    return {"window_s": seconds, "stop_fraction": stop_s / seconds, "stop_episodes_by_reason": episodes}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    stops = [r["time_to_stop_ms"] for r in runs if r.get("time_to_stop_ms") is not None]
    recs = [r["time_to_recover_s"] for r in runs if r.get("time_to_recover_s") is not None]
    complete = len(stops) == len(runs) and len(recs) == len(runs) and runs
    return {
        "time_to_stop_ms": max(stops) if complete else None,  # worst case over repetitions
        "time_to_recover_s": max(recs) if complete else None,
        "time_to_stop_ms_median": statistics.median(stops) if stops else None,
        "time_to_recover_s_median": statistics.median(recs) if recs else None,
        "stop_within_bound": bool(complete) and max(stops) <= STOP_BOUND_MS,
        "recover_within_bound": bool(complete) and max(recs) <= RECOVER_BOUND_S,
        "runs": runs,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_faults", description=__doc__.splitlines()[0])
    p.add_argument("--faults", default=",".join(FAULTS))
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--hosts", choices=["auto", "netns", "loopback"], default="auto")
    p.add_argument("--restart-delay-s", type=float, default=1.0)
    p.add_argument("--cut-s", type=float, default=2.0, help="link down this long (> the 1 s lease)")
    p.add_argument("--hang-s", type=float, default=2.0, help="SIGSTOP this long (> the 1 s lease)")
    p.add_argument("--hold-s", type=float, default=0.5, help="recovered = allowed to move this long")
    p.add_argument("--settle-s", type=float, default=1.0)
    p.add_argument("--settle-timeout-s", type=float, default=60.0)
    p.add_argument("--return-timeout-s", type=float, default=30.0)
    p.add_argument("--recover-timeout-s", type=float, default=20.0)
    p.add_argument("--gap-tolerance-s", type=float, default=0.07,
                   help="recovery: command gaps up to validity + this are jitter, not a stop")
    p.add_argument("--baseline-s", type=float, default=20.0, help="fault-free window measured first")
    p.add_argument("--keep-cell", action="store_true", help="keep the default robot workspace and OOD events")
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="extra environment for the services, e.g. HRC_SHIELD_WATCHDOG_S=0.08")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--log-dir", type=Path, default=None)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    exit_on_sigterm()
    faults = [f for f in ns.faults.split(",") if f]
    why_not = unavailable_reason() if ns.hosts != "loopback" else "loopback requested"
    if ns.hosts == "netns" and why_not:
        raise SystemExit(f"--hosts netns: {why_not}")
    use_lab = why_not is None
    log_dir = ns.log_dir or Path(tempfile.mkdtemp(prefix="bench_faults_"))
    env, args = {}, {}
    if not ns.keep_cell:
        env.update(CLEAR_CELL_ENV)
        args["pose2d"] = ["--ood-rate", "0"]
    env.update(dict(kv.split("=", 1) for kv in ns.env))
    lab = Lab(["r", "a", "b"]) if use_lab else None
    port = 7447 if use_lab else _free_port()
    results: dict[str, Any] = {}
    t_start = time.time()
    try:
        if lab is not None:
            lab.up()
        dep = Deployment(log_dir, lab=lab, port=port, env=env, service_args=args,
                         restart_delay_s=ns.restart_delay_s, probe_streams="cmd,occ,pose,alive")
        try:
            dep.start()
            if not wait_moving(dep, ns.settle_s, ns.settle_timeout_s, ns.gap_tolerance_s):
                raise RuntimeError(f"pipeline never let the robot move; logs in {log_dir}")
            results["_baseline"] = baseline(dep, ns.baseline_s)
            log.info("baseline (no fault): %s", results["_baseline"])
            for fault in faults:
                if fault == "cut_link" and lab is None:
                    results[fault] = {"time_to_stop_ms": None, "time_to_recover_s": None,
                                      "skipped": f"needs network namespaces: {why_not}"}
                    continue
                runs = [run_fault(dep, fault, ns) for _ in range(ns.reps)]
                results[fault] = summarise(runs)
        finally:
            dep.close()
    finally:
        if lab is not None:
            lab.down()
    meta = {
        "hosts": "netns: router on r, camera+pose2d on a, motion+shield+probe on b" if use_lab else f"loopback ({why_not})",
        "reps": ns.reps, "restart_delay_s": ns.restart_delay_s, "cut_s": ns.cut_s, "hang_s": ns.hang_s,
        "env": env, "hold_s": ns.hold_s, "gap_tolerance_s": ns.gap_tolerance_s, "stop_bound_ms": STOP_BOUND_MS, "recover_bound_s": RECOVER_BOUND_S,
        "cell": "default" if ns.keep_cell else f"shield {CLEAR_CELL_ENV} (off the person's path), pose2d --ood-rate 0",
        "definitions": __doc__,
        "machine": {"cpus": os.cpu_count(), "loadavg_start": os.getloadavg(), "platform": platform.platform()},
        "wall_s": time.time() - t_start, "log_dir": str(log_dir),
    }
    ns.out.parent.mkdir(parents=True, exist_ok=True)
    ns.out.write_text(json.dumps({**results, "_meta": meta}, indent=2) + "\n")
    log.info("wrote %s", ns.out)
    for f, r in results.items():
        if f.startswith("_"):
            continue
        log.info("%-12s time_to_stop_ms=%s time_to_recover_s=%s %s", f, _fmt(r.get("time_to_stop_ms")),
                 _fmt(r.get("time_to_recover_s")), r.get("skipped", ""))
    return 0


def exit_on_sigterm() -> None:
    """SIGTERM (timeout, CI) unwinds like Ctrl-C, so the finally blocks kill processes and delete namespaces."""
    def _raise(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, _raise)


def _fmt(v: float | None) -> str:
    return "null" if v is None else f"{v:.3f}"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


if __name__ == "__main__":
    raise SystemExit(main())
