"""Container health check: is *this* host's service instance alive on the wire?

``python -m shared.healthcheck --service motion`` exits 0 when the router is reachable (with the
same HRC_ZENOH_* identity as the service) and a liveliness token ``hrc/alive/<service>/<instance>``
of this host exists, 1 otherwise. A process that is up but never reached the router is unhealthy.
The instance name follows :func:`shared.service.default_instance` (``HRC_INSTANCE`` or
``<hostname>-<pid>``; the pid differs, so the hostname prefix is matched)."""
from __future__ import annotations

import argparse
import json
import os
import socket

import zenoh

from shared import keys
from shared.zenoh_session import ZenohConfig, build_config


def instance_pattern(service: str) -> str:
    inst = os.environ.get("HRC_INSTANCE")
    if inst:
        return keys.alive(service, inst)
    host = socket.gethostname().replace(".", "-") or "host"
    return keys.alive(service, host + "-") + "$*"


def check(service: str, timeout_s: float) -> bool:
    conf = build_config(ZenohConfig())
    conf.insert_json5("connect/timeout_ms", json.dumps(int(timeout_s * 1000)))  # fail, not retry forever
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        return False
    try:
        replies = session.liveliness().get(instance_pattern(service), timeout=timeout_s)
        return any(r.ok is not None for r in replies)
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m shared.healthcheck", description=__doc__.splitlines()[0])
    p.add_argument("--service", required=True)
    p.add_argument("--timeout-s", type=float, default=2.0)
    ns = p.parse_args(argv)
    return 0 if check(ns.service, ns.timeout_s) else 1


if __name__ == "__main__":
    raise SystemExit(main())
