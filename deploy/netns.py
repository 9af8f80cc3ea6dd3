"""A lab of "hosts" on one L2 segment, built from Linux network namespaces (root, no Docker).

Why: multi-host faults (a cut cable, a dead host) cannot be produced on loopback. Each host is a
namespace with one ``eth0`` on a bridge that lives in its own namespace, so nothing touches the
machine's real network and every name carries a per-lab tag (several labs can coexist). Recipe:
docs/notes/zenoh.md §3. Processes run with ``ip netns exec`` (same filesystem and clock, so one-way
latencies are measurable). Always use it as a context manager: it kills every process in its
namespaces and deletes them, also after a failure."""
from __future__ import annotations

import logging
import os
import secrets
import shutil
import signal
import subprocess
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True, timeout=10)


def unavailable_reason() -> str | None:
    """Why a lab cannot be built here (None when it can): needs root, iproute2 and netns support."""
    if os.name != "posix" or not Path("/proc/self/ns/net").exists():
        return "Linux network namespaces not available on this OS"
    if os.geteuid() != 0:
        return "network namespaces need root (run as root, e.g. in the project's CI container)"
    if shutil.which("ip") is None:
        return "iproute2 ('ip') not installed"
    probe = f"hrcprobe{secrets.token_hex(3)}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"'ip netns add' failed: {r.stderr.strip()}"
    try:
        r = _ip("link", "add", f"vp{probe[-6:]}", "netns", probe, "type", "veth", "peer", "name", "eth0",
                "netns", probe, check=False)
        if r.returncode != 0:
            return f"cannot create veth pairs: {r.stderr.strip()}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


class Lab:
    """Hosts ``names`` at ``<subnet>.<10+i>/24`` on a bridge. ``lab.addr('r')`` -> '10.203.0.10'."""

    def __init__(self, names: Sequence[str], subnet: str = "10.203.0", tag: str | None = None) -> None:
        if not names or len(set(names)) != len(names):
            raise ValueError("need distinct host names")
        self.tag = tag or secrets.token_hex(2)
        self.names = list(names)
        self.subnet = subnet
        self.lan = f"hrc{self.tag}lan"
        self._procs: list[subprocess.Popen[bytes]] = []

    # ------------------------------------------------------------ topology
    def ns(self, host: str) -> str:
        return f"hrc{self.tag}{host}"

    def veth(self, host: str) -> str:
        return f"v{self.tag}{host}"[:15]  # host side, inside the LAN namespace (IFNAMSIZ 16)

    def addr(self, host: str) -> str:
        return f"{self.subnet}.{10 + self.names.index(host)}"

    def up(self) -> "Lab":
        try:
            _ip("netns", "add", self.lan)
            _ip("-n", self.lan, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.lan, "link", "set", "br0", "up")
            _ip("-n", self.lan, "link", "set", "lo", "up")
            for h in self.names:
                ns, v = self.ns(h), self.veth(h)
                _ip("netns", "add", ns)
                _ip("link", "add", v, "netns", self.lan, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("-n", self.lan, "link", "set", v, "master", "br0")
                _ip("-n", self.lan, "link", "set", v, "up")
                _ip("-n", ns, "addr", "add", f"{self.addr(h)}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.down()
            raise
        log.info("lab %s up: %s", self.tag, ", ".join(f"{h}={self.addr(h)}" for h in self.names))
        return self

    def __enter__(self) -> "Lab":
        return self.up()

    def __exit__(self, *exc: object) -> None:
        self.down()

    # ------------------------------------------------------------ processes
    def argv(self, host: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def spawn(self, host: str, argv: Sequence[str], **popen: object) -> subprocess.Popen[bytes]:
        """Start a process on ``host`` (``ip netns exec`` execs it: the pid is the process itself)."""
        p = subprocess.Popen(self.argv(host, argv), **popen)  # type: ignore[call-overload]
        self._procs.append(p)
        return p

    def pids(self, host: str) -> list[int]:
        r = _ip("netns", "pids", self.ns(host), check=False)
        return [int(x) for x in r.stdout.split()]

    def kill_host(self, host: str) -> list[int]:
        """Power loss of a host: SIGKILL every process in its namespace."""
        pids = self.pids(host)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return pids

    # ------------------------------------------------------------ faults
    def cut(self, host: str) -> None:
        """Pull the host's cable (no FIN is sent: peers only notice by silence / lease)."""
        _ip("-n", self.lan, "link", "set", self.veth(host), "down")

    def restore(self, host: str) -> None:
        _ip("-n", self.lan, "link", "set", self.veth(host), "up")

    # ------------------------------------------------------------ clean-up
    def down(self) -> None:
        """Kill everything in the lab's namespaces, then delete them (idempotent)."""
        for h in self.names:
            if self.ns(h) in _list_netns():
                self.kill_host(h)
        for p in self._procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for ns in [self.ns(h) for h in self.names] + [self.lan]:
            if ns in _list_netns():
                _ip("netns", "del", ns, check=False)
        left = [ns for ns in _list_netns() if ns.startswith(f"hrc{self.tag}")]
        if left:
            log.warning("lab %s: namespaces left behind: %s", self.tag, left)


def _list_netns() -> list[str]:
    r = _ip("netns", "list", check=False)
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
