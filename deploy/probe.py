"""The executor's view of the wire: every shield command, occupancy, pose, frame and liveliness
event with its arrival time, as JSON lines (``python -m deploy.probe``) or callbacks (in-process).

Why: fault and latency figures must be measured from outside the services, the way a robot
executor or an external consumer sees them. An executor treats a command as binding only until its
``valid_until``; after that it brakes on its own, so :func:`effective_stop_time` turns a command log
into "when was the robot told (or left) to stop". Arrival times are ``time.time()`` so they compare
with capture stamps on the same machine (network namespaces share the clock)."""
from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from shared import keys
from shared.codec import decode
from shared.errors import WireError
from shared.messages import Frame, Occupancy, Pose3D, ShieldCommand
from shared.zenoh_session import ZenohConfig, open_session

Event = dict[str, Any]
STREAMS = ("cmd", "occ", "pose", "frame", "alive")
# Durations are differences of epoch stamps (float64 resolves ~0.2 us at today's epoch): a run that lasts
# ``hold_s`` to within this counts as lasting it, so equal runs are not told apart by rounding.
DURATION_EPS_S = 1e-6


class Probe:
    """Subscribes to the chosen streams and hands each arrival to ``sink`` as a flat dict.

    Decoding happens on Zenoh's callback thread (no Zenoh calls there); the sink must be quick."""

    def __init__(self, session: zenoh.Session, sink: Callable[[Event], None], streams: Iterable[str] = STREAMS,
                 robot: str = "panda") -> None:
        self.sink = sink
        self._subs: list[Any] = []
        want = set(streams)
        unknown = want - set(STREAMS)
        if unknown:
            raise ValueError(f"unknown streams {sorted(unknown)}; known {STREAMS}")
        if "cmd" in want:
            self._subs.append(session.declare_subscriber(keys.shield_command(robot), self._on_cmd))
        if "occ" in want:
            self._subs.append(session.declare_subscriber(keys.ALL_OCCUPANCY, self._on_occ))
        if "pose" in want:
            self._subs.append(session.declare_subscriber(keys.ALL_POSE3D, self._on_pose))
        if "frame" in want:
            self._subs.append(session.declare_subscriber(keys.ALL_FRAMES, self._on_frame))
        if "alive" in want:
            self._subs.append(session.liveliness().declare_subscriber(keys.ALL_ALIVE, self._on_alive, history=True))

    def _decode(self, cls: type, sample: zenoh.Sample, kind: str) -> tuple[Any, int, float] | None:
        t = time.time()
        payload = sample.payload.to_bytes()
        try:
            return decode(cls, payload), len(payload), t
        except WireError as exc:
            self.sink({"k": "bad", "t": t, "stream": kind, "key": str(sample.key_expr), "reason": exc.reason})
            return None

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        r = self._decode(ShieldCommand, sample, "cmd")
        if r:
            m, n, t = r
            self.sink({"k": "cmd", "t": t, "seq": m.seq, "stamp": m.stamp, "state": m.state, "reason": m.reason,
                       "valid_until": m.valid_until, "data_stamp": m.data_stamp, "size": n})

    def _on_occ(self, sample: zenoh.Sample) -> None:
        r = self._decode(Occupancy, sample, "occ")
        if r:
            m, n, t = r
            self.sink({"k": "occ", "t": t, "human": m.human, "seq": m.seq, "stamp": m.stamp, "ood": m.ood,
                       "fallback": m.fallback, "size": n})

    def _on_pose(self, sample: zenoh.Sample) -> None:
        r = self._decode(Pose3D, sample, "pose")
        if r:
            m, n, t = r
            self.sink({"k": "pose", "t": t, "human": m.human, "seq": m.seq, "stamp": m.stamp, "ood": m.ood, "size": n})

    def _on_frame(self, sample: zenoh.Sample) -> None:
        r = self._decode(Frame, sample, "frame")
        if r:
            m, n, t = r
            self.sink({"k": "frame", "t": t, "cam": m.cam, "seq": m.seq, "stamp": m.stamp, "size": n})

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.sink({"k": "alive", "t": time.time(), "key": str(sample.key_expr),
                   "kind": "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"})

    def undeclare(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()


# ---------------------------------------------------------------- the executor's reading of a log


@dataclass(frozen=True)
class Span:
    t0: float
    t1: float
    state: str  # CONTINUE / SLOW / STOP as the executor applies it
    reason: str  # the command's reason, or 'expired' (valid_until passed with no newer command)


def timeline(cmds: Sequence[Event], end: float) -> list[Span]:
    """The executor's state over time from commands in arrival order: each command rules from its
    arrival until the next one, except that a non-STOP command is void after its ``valid_until``."""
    spans: list[Span] = []
    for j, c in enumerate(cmds):
        t_next = cmds[j + 1]["t"] if j + 1 < len(cmds) else max(end, c["t"])
        if c["state"] == "STOP" or c["valid_until"] >= t_next:
            spans.append(Span(c["t"], t_next, c["state"], c["reason"]))
        else:
            t_exp = max(c["valid_until"], c["t"])
            spans.append(Span(c["t"], t_exp, c["state"], c["reason"]))
            spans.append(Span(t_exp, t_next, "STOP", "expired"))
    return spans


def with_slack(cmds: Sequence[Event], slack_s: float) -> list[Event]:
    """Commands with ``valid_until`` extended by ``slack_s``: gaps shorter than that (scheduling
    jitter of a loaded machine) do not count as a stop, e.g. when judging recovery."""
    return [{**c, "valid_until": c["valid_until"] + slack_s} for c in cmds]


def first_stop(spans: Sequence[Span], after: float) -> Span | None:
    """The span in which the executor is first stopped at or after ``after`` (t0 clipped to it)."""
    for sp in spans:
        if sp.t1 > after and sp.state == "STOP":
            return Span(max(sp.t0, after), sp.t1, sp.state, sp.reason)
    return None


def first_moving(spans: Sequence[Span], after: float, hold_s: float) -> float | None:
    """Start of the first run of non-STOP spans at or after ``after`` that lasts ``hold_s``."""
    start: float | None = None
    for sp in spans:
        if sp.t1 <= after:
            continue
        if sp.state == "STOP":
            start = None
            continue
        if sp.t1 <= max(sp.t0, after):
            continue  # a zero-length span (command void on arrival) is no movement
        if start is None:
            start = max(sp.t0, after)
        if sp.t1 - start >= hold_s - DURATION_EPS_S:
            return start
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.probe", description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--user", default="")
    p.add_argument("--password", default="")
    p.add_argument("--streams", default="cmd,occ,alive", help=f"comma-separated of {','.join(STREAMS)}")
    p.add_argument("--robot", default="panda")
    p.add_argument("--duration", type=float, default=None)
    ns = p.parse_args(argv)
    out: queue.SimpleQueue[Event] = queue.SimpleQueue()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    session = open_session(ZenohConfig(connect=[ns.connect], user=ns.user, password=ns.password))
    probe = Probe(session, out.put, [s for s in ns.streams.split(",") if s], ns.robot)
    sys.stdout.write(json.dumps({"k": "ready", "t": time.time()}) + "\n")
    sys.stdout.flush()
    t_end = None if ns.duration is None else time.monotonic() + ns.duration
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            try:
                ev = out.get(timeout=0.1)
            except queue.Empty:
                continue
            sys.stdout.write(json.dumps(ev) + "\n")
            while True:
                try:
                    sys.stdout.write(json.dumps(out.get_nowait()) + "\n")
                except queue.Empty:
                    break
            sys.stdout.flush()
    except BrokenPipeError:
        pass
    finally:
        probe.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
