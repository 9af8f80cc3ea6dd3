"""Embedded default: one command starts a Zenoh router and the four services as separate processes.

Each child is a real process talking over the real router on loopback, exactly as under compose. The
launcher supervises them (a crashed child is restarted after ``restart_delay_s``, as compose's
``restart: unless-stopped`` does), prints a status line from the wire, and stops everything on
Ctrl-C / SIGTERM / ``--duration``, leaving no orphans (children also get SIGTERM if the launcher dies,
via PR_SET_PDEATHSIG). The renderer is an observer: it runs at a lower CPU priority (``--render-nice``)
so that drawing the video never takes cycles from the safety loop on a small machine (on 2 cores it
made the shield miss its 10 ms period in ~11 % of cycles at normal priority, ~1 % without it)."""
from __future__ import annotations

import argparse
import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.motion.config import DEFAULT_SLU_BASIS
from shared import keys
from shared.artefacts import chain_tau_path
from shared.base_pose import parse_base_pose
from shared.inbox import Inbox
from shared.logs import setup_logging
from shared.messages import Occupancy, ShieldStatus
from shared.metrics import Counters
from shared.zenoh_session import DEFAULT_ROUTER, ZenohConfig, open_session

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ("camera", "pose2d", "motion", "shield")


def chain_tau_for(basis: str) -> Path:
    """The simulated-chain tau of an SLU basis given as the service takes it (relative to the repo root,
    or absolute)."""
    return chain_tau_path(ROOT / basis)


def _flag(argv: list[str], name: str) -> str | None:
    """The value of ``--name X`` / ``--name=X`` in a child's extra flags (the last one wins, as argparse)."""
    value = None
    for i, a in enumerate(argv):
        if a == f"--{name}" and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(f"--{name}="):
            value = a.split("=", 1)[1]
    return value


def simulated_chain_env(env: dict[str, str], extra: dict[str, list[str]] | None = None) -> dict[str, str]:
    """With the simulated camera and 2D detector (the embedded default), SLU_mot's tau calibrated on
    that chain (``HRC_MOTION_SLU_TAU``) for the basis in use (``HRC_MOTION_SLU_ARTEFACT``, default the
    shipped one), when that basis has one: the training-input tau would flag ~1/3 of its
    in-distribution windows. Any explicit choice (env or ``--slu-tau`` in ``--motion-args``, which
    wins) is kept; a network without its own basis is left to the service to refuse. ``extra``: the
    children's extra flags (``--camera-args "--backend devices"`` also means real sensors)."""
    extra = extra or {}
    camera = _flag(extra.get("camera", []), "backend") or env.get("HRC_CAMERA_BACKEND", "sim")
    pose2d = _flag(extra.get("pose2d", []), "backend") or env.get("HRC_POSE2D_BACKEND", "sim")
    simulated = camera == "sim" and pose2d == "sim"
    basis = env.get("HRC_MOTION_SLU_ARTEFACT") or ("" if env.get("HRC_MOTION_SLU_MODEL") else str(DEFAULT_SLU_BASIS))
    if simulated and basis and "HRC_MOTION_SLU_TAU" not in env and chain_tau_for(basis).is_file():
        return dict(env, HRC_MOTION_SLU_TAU=str(chain_tau_for(basis)))
    return env


def robot_base_env(env: dict[str, str], spec: str) -> dict[str, str]:
    """One robot base pose for the shield (``HRC_SHIELD_ROBOT_BASE``) and the simulated camera
    (``HRC_CAMERA_ROBOT_BASE``: it builds its cell round the robot), so the two cannot disagree by accident;
    a per-service variable already set is kept. A malformed pose is refused here, before anything starts."""
    if not spec:
        return env
    parse_base_pose(spec)
    return {"HRC_SHIELD_ROBOT_BASE": spec, "HRC_CAMERA_ROBOT_BASE": spec, **env}


_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def _child_setup(nice: int) -> Callable[[], None]:
    def setup() -> None:
        _die_with_parent()
        if nice:
            os.nice(nice)
    return setup


CONFIG_ERROR_RC = 2  # a service's exit code when it refuses its flags, environment or settings (argparse's)


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    died_at: float | None = None
    log_path: Path | None = None
    nice: int = 0  # added to the launcher's niceness (lower priority); only ever raised
    log_start: int = 0  # size of the log file when this run of the child started

    def last_lines(self, n: int = 3) -> list[str]:
        """The last ``n`` non-empty lines this run of the child wrote to its log (why it exited); [] without
        a log file. Logs are appended across runs, so nothing from before its start is shown."""
        if self.log_path is None or not self.log_path.is_file():
            return []
        with open(self.log_path, "rb") as f:
            f.seek(max(f.seek(0, os.SEEK_END) - 8192, self.log_start))
            lines = [ln.strip() for ln in f.read().decode("utf-8", "replace").splitlines() if ln.strip()]
        return lines[-n:]

    def start(self, env: dict[str, str], log_dir: Path | None) -> None:
        out = None
        if log_dir is not None:
            self.log_path = log_dir / f"{self.name}.log"
            out = open(self.log_path, "ab")
            self.log_start = out.seek(0, os.SEEK_END)
        self.proc = subprocess.Popen(self.argv, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT if out else None,
                                     preexec_fn=_child_setup(self.nice))
        self.died_at = None


@dataclass
class Monitor:
    """Watches the pipeline's output on the wire for the status line."""

    session: object
    counters: Counters = field(default_factory=Counters)

    def __post_init__(self) -> None:
        self.occ = Inbox(self.session, keys.ALL_OCCUPANCY, Occupancy, self.counters, name="occupancy")
        self.status = Inbox(self.session, "hrc/shield/*/status", ShieldStatus, self.counters, name="status")
        self._last_n = 0
        self._last_t = time.monotonic()

    def line(self) -> str:
        now = time.monotonic()
        n = self.counters.get("accepted.occupancy")
        rate = (n - self._last_n) / max(now - self._last_t, 1e-6)
        self._last_n, self._last_t = n, now
        parts = [f"occupancy {rate:5.1f} Hz"]
        for k, r in sorted(self.occ.latest().items()):
            o = r.msg
            flags = "".join(f" {f.upper()}" for f in o.flags)
            fb = " FALLBACK" if o.fallback else ""
            parts.append(f"{keys.chunk(k, 2)}:{o.mode}{fb}{flags} r0={o.radii[0].max():.2f}m")
        for k, r in sorted(self.status.latest().items()):
            s = r.msg
            sep = "-" if s.min_separation_m is None else f"{s.min_separation_m:.2f}m"
            parts.append(f"shield[{keys.chunk(k, 2)}] {s.state} sep={sep} ({s.reason}) cycle p99={s.cycle_ms_p99:.1f}ms")
        return " | ".join(parts)


def build_children(endpoint: str, with_router: bool, render: str | None, duration: float | None,
                   extra: dict[str, list[str]], render_nice: int = 10) -> list[Child]:
    py = sys.executable
    host_port = endpoint
    children = []
    if with_router:
        children.append(Child("router", [py, "-m", "shared.router", "--listen", host_port]))
    for name in PIPELINE:
        children.append(Child(name, [py, "-m", f"services.{name}", "--zenoh-connect", endpoint, *extra.get(name, [])]))
    if render:
        d = ["--duration", str(max(duration - 3.0, 1.0))] if duration else []
        children.append(Child("render", [py, "-m", "tools.render_run", "--zenoh-connect", endpoint, "--out", render, *d],
                              nice=max(render_nice, 0)))
    return children


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--endpoint", default=os.environ.get("HRC_ROUTER_ENDPOINT", DEFAULT_ROUTER),
                   help="router endpoint the services connect to")
    p.add_argument("--no-router", action="store_true", help="use an already running router at --endpoint")
    p.add_argument("--render", default="out/run.mp4", help="render the run to this video ('' to disable)")
    p.add_argument("--render-nice", type=int, default=10,
                   help="niceness added to the renderer (an observer; 0 = same priority as the services)")
    p.add_argument("--log-dir", default="out/logs", help="child logs go here ('' = this terminal)")
    p.add_argument("--no-restart", action="store_true", help="do not restart crashed services")
    p.add_argument("--restart-delay-s", type=float, default=1.0)
    p.add_argument("--status-every-s", type=float, default=2.0)
    p.add_argument("--robot-base", default=os.environ.get("HRC_ROBOT_BASE", ""),
                   help="the robot base's pose in the world, 'x y z roll pitch yaw' (m, rad), for the shield and the "
                        "simulated cell (env HRC_ROBOT_BASE; default: at the world origin)")
    for name in PIPELINE:
        p.add_argument(f"--{name}-args", default="", help=f"extra flags for services.{name} (one string)")
    ns = p.parse_args(argv)
    log = setup_logging("launcher")
    log_dir = Path(ns.log_dir) if ns.log_dir else None
    if log_dir:
        (ROOT / log_dir).mkdir(parents=True, exist_ok=True)
        log_dir = ROOT / log_dir
    if ns.render:
        (ROOT / ns.render).parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), PYTHONUNBUFFERED="1")
    extra = {n: getattr(ns, f"{n}_args").split() for n in PIPELINE}
    env = robot_base_env(simulated_chain_env(env, extra), ns.robot_base)
    children = build_children(ns.endpoint, not ns.no_router, ns.render or None, ns.duration, extra, ns.render_nice)

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    t_end = time.monotonic() + ns.duration if ns.duration else None

    log.info("starting %d processes; router endpoint %s; logs in %s", len(children), ns.endpoint, log_dir or "terminal")
    for c in children:
        c.start(env, log_dir)
        log.info("  %-7s pid %-7d %s", c.name, c.proc.pid, " ".join(c.argv[1:]))
        if c.name == "router":
            time.sleep(0.5)  # not needed for correctness (clients retry), only for a quieter start
    session = open_session(ZenohConfig(connect=[ns.endpoint]))
    monitor = Monitor(session)
    next_status = time.monotonic() + ns.status_every_s
    exit_code = 0
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(0.1)
            now = time.monotonic()
            for c in children:
                rc = c.proc.poll()
                if rc is None:
                    continue
                if c.name == "render" and rc == 0:
                    continue
                if c.died_at is None:
                    c.died_at = now
                    log.warning("%s (pid %d) exited with %s%s", c.name, c.proc.pid, rc,
                                "".join(f"\n    | {ln}" for ln in c.last_lines()))
                if rc == CONFIG_ERROR_RC:  # refused its settings: a restart would refuse them again
                    log.error("%s refused its configuration (see above); stopping the run", c.name)
                    exit_code = CONFIG_ERROR_RC
                    stop.set()
                    break
                if not ns.no_restart and now - c.died_at >= ns.restart_delay_s:
                    c.restarts += 1
                    c.start(env, log_dir)
                    log.warning("restarted %s as pid %d (restart %d)", c.name, c.proc.pid, c.restarts)
            if now >= next_status:
                next_status = now + ns.status_every_s
                log.info("%s", monitor.line())
    finally:
        log.info("stopping")
        session.close()
        for c in reversed(children):
            if c.proc and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 8.0
        for c in reversed(children):
            if c.proc is None:
                continue
            try:
                c.proc.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in time: SIGKILL", c.name)
                c.proc.kill()
                c.proc.wait()
        log.info("all processes stopped%s", f"; video: {ns.render}" if ns.render else "")
    return exit_code
