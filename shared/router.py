"""The embedded Zenoh router: a Python session in router mode is a real router.

``python -m shared.router --listen tcp/127.0.0.1:7447`` (what `make run` starts). In a real deployment
use the eclipse/zenoh image instead (compose.yaml)."""
from __future__ import annotations

import argparse
import signal
import threading

from shared.config import dump
from shared.logs import setup_logging
from shared.zenoh_session import DEFAULT_ROUTER, ZenohConfig, open_session


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m shared.router", description=__doc__.splitlines()[0])
    p.add_argument("--listen", default=DEFAULT_ROUTER, help="comma-separated endpoints")
    p.add_argument("--lease-ms", type=int, default=1000)
    p.add_argument("--config-file", default="", help="Zenoh JSON5 config (e.g. access control)")
    p.add_argument("--duration", type=float, default=None)
    ns = p.parse_args(argv)
    log = setup_logging("router")
    cfg = ZenohConfig(mode="router", listen=ns.listen.split(","), connect=[], lease_ms=ns.lease_ms,
                      config_file=ns.config_file)
    log.info("config %s", dump(cfg))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(cfg)
    try:
        log.info("router up, listening on %s", ",".join(cfg.listen))
        stop.wait(ns.duration)
    finally:
        session.close()
        log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
