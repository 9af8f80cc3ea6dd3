"""The pipeline deployed on hosts for fault experiments: router on ``r``, camera + pose2d on ``a``,
motion + shield + the executor probe on ``b`` (a :class:`deploy.netns.Lab`), or all on loopback.

Why its own supervisor (not ``python -m services``): fault experiments need every process's pid, to
place processes on different hosts, and to know when a component came back. Like compose's
``restart: unless-stopped`` (and the launcher), a process that exits is restarted after
``restart_delay_s``; nothing else is ever done by hand. Every start, exit and fault is an event with a
``time.time()`` stamp, on the same clock as the probe's arrival times."""
from __future__ import annotations

import bisect
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.netns import Lab
from services.launcher import simulated_chain_env

log = logging.getLogger(__name__)
ROOT = Path(__file__).resolve().parents[1]
PLACEMENT = {"router": "r", "camera": "a", "pose2d": "a", "motion": "b", "shield": "b", "probe": "b"}
SERVICES = ("camera", "pose2d", "motion", "shield")


@dataclass
class Proc:
    name: str
    host: str
    argv: list[str]
    restart: bool = True
    popen: subprocess.Popen[bytes] | None = None
    died_at: float | None = None
    restarts: int = 0

    @property
    def pid(self) -> int:
        assert self.popen is not None
        return self.popen.pid


@dataclass
class Deployment:
    """Start with :meth:`start`, inject faults, read :attr:`events`; :meth:`close` always."""

    log_dir: Path
    lab: Lab | None = None
    port: int = 7447
    env: dict[str, str] = field(default_factory=dict)
    service_args: dict[str, list[str]] = field(default_factory=dict)
    restart_delay_s: float = 1.0
    probe_streams: str = "cmd,occ,alive"
    zenoh_config_file: str = ""  # JSON5 applied first by every process (router, services, probe)
    python: str = sys.executable

    def __post_init__(self) -> None:
        host = self.lab.addr("r") if self.lab else "127.0.0.1"
        self.endpoint = f"tcp/{host}:{self.port}"
        self.procs: dict[str, Proc] = {}
        self.events: list[dict[str, Any]] = []
        self._by_kind: dict[str, tuple[list[float], list[dict[str, Any]]]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._held: set[str] = set()
        self._threads: list[threading.Thread] = []
        self.log_dir.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------ processes
    def _env(self) -> dict[str, str]:
        extra = {"HRC_ZENOH_CONFIG_FILE": self.zenoh_config_file} if self.zenoh_config_file else {}
        # as the launcher: on the simulated chain, SLU_mot's tau calibrated for that chain
        return simulated_chain_env(dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", **extra, **self.env),
                                   self.service_args)

    def _spawn(self, p: Proc) -> None:
        out = open(self.log_dir / f"{p.name}.log", "ab")
        stdout = subprocess.PIPE if p.name == "probe" else out
        popen: dict[str, Any] = dict(cwd=ROOT, env=self._env(), stdout=stdout, stderr=out)
        p.popen = self.lab.spawn(p.host, p.argv, **popen) if self.lab else subprocess.Popen(p.argv, **popen)
        out.close()
        p.died_at = None
        self.record("start", name=p.name, pid=p.popen.pid, host=p.host)
        if p.name == "probe":
            t = threading.Thread(target=self._read_probe, args=(p.popen,), daemon=True)
            t.start()
            self._threads.append(t)

    def _read_probe(self, popen: subprocess.Popen[bytes]) -> None:
        assert popen.stdout is not None
        for line in popen.stdout:
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            self._add(ev)

    def _add(self, ev: dict[str, Any]) -> None:
        with self._lock:
            self.events.append(ev)
            ts, evs = self._by_kind.setdefault(ev["k"], ([], []))
            ts.append(ev["t"])
            evs.append(ev)

    def record(self, kind: str, **fields: Any) -> float:
        t = time.time()
        self._add({"k": kind, "t": t, **fields})
        return t

    def start(self) -> None:
        py = self.python
        cfg = ["--config-file", self.zenoh_config_file] if self.zenoh_config_file else []
        self.procs["router"] = Proc("router", PLACEMENT["router"],
                                    [py, "-m", "shared.router", "--listen", self.endpoint, *cfg])
        for name in SERVICES:
            self.procs[name] = Proc(name, PLACEMENT[name], [py, "-m", f"services.{name}", "--zenoh-connect",
                                                             self.endpoint, *self.service_args.get(name, [])])
        self.procs["probe"] = Proc("probe", PLACEMENT["probe"], [py, "-m", "deploy.probe", "--connect", self.endpoint,
                                                                  "--streams", self.probe_streams])
        for p in self.procs.values():
            self._spawn(p)
        t = threading.Thread(target=self._supervise, daemon=True)
        t.start()
        self._threads.append(t)

    def _supervise(self) -> None:
        while not self._stop.wait(0.02):
            now = time.time()
            for p in list(self.procs.values()):
                if p.popen is None or p.popen.poll() is None or p.name in self._held:
                    continue
                if p.died_at is None:
                    p.died_at = now
                    self.record("exit", name=p.name, rc=p.popen.returncode)
                if p.restart and now - p.died_at >= self.restart_delay_s:
                    p.restarts += 1
                    self._spawn(p)

    # ------------------------------------------------------------ faults
    def kill(self, name: str, sig: int = signal.SIGKILL) -> float:
        t = self.record("fault", what=f"signal {sig}", name=name)
        os.kill(self.procs[name].pid, sig)
        return t

    def hold(self, name: str, held: bool = True) -> None:
        """Keep the supervisor from restarting ``name`` (a host that stays down)."""
        (self._held.add if held else self._held.discard)(name)

    def kill_host(self, host: str) -> float:
        assert self.lab is not None, "host faults need a lab"
        t = self.record("fault", what="kill_host", host=host)
        self.lab.kill_host(host)
        return t

    def cut(self, host: str) -> float:
        assert self.lab is not None, "link faults need a lab"
        t = self.record("fault", what="cut", host=host)
        self.lab.cut(host)
        return t

    def restore(self, host: str) -> float:
        assert self.lab is not None
        self.lab.restore(host)
        return self.record("restore", host=host)

    # ------------------------------------------------------------ reading
    def select(self, kind: str, after: float = 0.0, pred: Callable[[dict[str, Any]], bool] | None = None) -> list[dict[str, Any]]:
        with self._lock:
            ts, all_evs = self._by_kind.get(kind, ([], []))
            # arrivals are appended in (nearly) time order: bisect, with a margin for reordering
            i = max(bisect.bisect_left(ts, after) - 64, 0)
            evs = [e for e in all_evs[i:] if e["t"] >= after]
        evs.sort(key=lambda e: e["t"])
        return [e for e in evs if pred is None or pred(e)]

    def wait_for(self, cond: Callable[[], Any], timeout_s: float, poll_s: float = 0.05) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r = cond()
            if r:
                return r
            time.sleep(poll_s)
        return None

    def alive_put(self, service: str, after: float) -> float | None:
        """Arrival of the first liveliness PUT of ``service`` after ``after`` (it is back on the wire)."""
        evs = self.select("alive", after, lambda e: e["kind"] == "PUT" and e["key"].split("/")[2] == service)
        return evs[0]["t"] if evs else None

    # ------------------------------------------------------------ clean-up
    def close(self) -> None:
        self._stop.set()
        for p in reversed(list(self.procs.values())):
            if p.popen is not None and p.popen.poll() is None:
                try:
                    p.popen.send_signal(signal.SIGCONT)
                    p.popen.terminate()
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 6.0
        for p in self.procs.values():
            if p.popen is None:
                continue
            try:
                p.popen.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait()
        for t in self._threads:
            t.join(1.0)
