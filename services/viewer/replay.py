"""``python -m services.viewer replay FILE.mcap``: a raw recording back into the viewer (WebSocket
and/or scene MCAP) at its recorded pace, or back onto Zenoh (``--republish``) for the real services.

No router is needed to view a recording; ``--republish`` needs one (the payloads are re-put as
recorded, so consumers re-validate them, and stale stamps are rejected as such)."""
from __future__ import annotations

import argparse
import signal
import threading
import time

from services.viewer.recording import decoded, read
from services.viewer.viewer import Viewer
from shared.logs import setup_logging
from shared.metrics import Counters
from shared.zenoh_session import ZenohConfig, open_session


def replay_to_viewer(path: str, viewer: Viewer, speed: float, stop: threading.Event) -> int:
    """Feed every decodable message to ``viewer`` in log-time order; returns how many were shown."""
    t0_wall, t0_log, shown = time.monotonic(), None, 0
    for rec, msg, reason in decoded(path):
        if stop.is_set():
            break
        if msg is None:
            viewer.counters.inc(f"replay.skipped.{reason}")
            continue
        t0_log = rec.log_time_ns if t0_log is None else t0_log
        if speed > 0:
            due = t0_wall + (rec.log_time_ns - t0_log) / 1e9 / speed
            if stop.wait(max(due - time.monotonic(), 0.0)):
                break
        viewer.publish(rec.key, msg)
        shown += 1
    return shown


def republish(path: str, connect: str, speed: float, stop: threading.Event) -> int:
    session = open_session(ZenohConfig(connect=[connect]))
    try:
        t0_wall, t0_log, n = time.monotonic(), None, 0
        for rec in read(path):
            t0_log = rec.log_time_ns if t0_log is None else t0_log
            if speed > 0 and stop.wait(max(t0_wall + (rec.log_time_ns - t0_log) / 1e9 / speed - time.monotonic(), 0.0)):
                break
            session.put(rec.key, rec.payload)
            n += 1
        return n
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.viewer replay", description=__doc__.splitlines()[0])
    p.add_argument("file")
    p.add_argument("--speed", type=float, default=1.0, help="1: recorded pace; 0: as fast as possible")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--scene-mcap", default="", help="also write the scene to this MCAP")
    p.add_argument("--no-serve", action="store_true", help="no WebSocket (e.g. only --scene-mcap)")
    p.add_argument("--republish", default="", help="put the raw messages back on Zenoh at this router instead")
    p.add_argument("--hold-s", type=float, default=0.0, help="keep serving this long after the end")
    p.add_argument("--loop", action="store_true")
    ns = p.parse_args(argv)
    log = setup_logging("viewer")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    if ns.republish:
        n = republish(ns.file, ns.republish, ns.speed, stop)
        log.info("republished %d messages from %s to %s", n, ns.file, ns.republish)
        return 0
    counters = Counters()
    viewer = Viewer(ns.host, ns.port, ns.scene_mcap, serve=not ns.no_serve, counters=counters, name="hrc replay")
    try:
        while True:
            n = replay_to_viewer(ns.file, viewer, ns.speed, stop)
            log.info("replayed %d messages from %s; counters %s", n, ns.file, counters.snapshot())
            if not ns.loop or stop.is_set():
                break
        stop.wait(ns.hold_s)
    finally:
        viewer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
