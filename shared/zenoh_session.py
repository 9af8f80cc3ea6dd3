"""Zenoh session factory: client (every service) or router (embedded default), from settings.

Defaults follow docs/notes/zenoh.md: lease 1 s (a hung peer is noticed in about a second),
connect retry forever (start order does not matter), multicast scouting off, SHM off (portable)."""
from __future__ import annotations

import json
import logging
import threading
from typing import Literal

import zenoh
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.config import CsvList

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
OPEN_ATTEMPT_MS = 1000


class ZenohConfig(BaseSettings):
    """How a process joins the Zenoh network (env ``HRC_ZENOH_*``, flags ``--zenoh-*``)."""

    model_config = SettingsConfigDict(env_prefix="HRC_ZENOH_", extra="ignore")

    mode: Literal["client", "peer", "router"] = Field("client", description="Zenoh mode")
    connect: CsvList = Field(default_factory=lambda: [DEFAULT_ROUTER],
                             description="endpoints to connect to (a router: only routers named here, none by default)")
    listen: CsvList = Field(default_factory=list, description="endpoints to listen on (router: its port)")
    lease_ms: int = Field(1000, ge=100, description="transport lease; keep-alive every lease/4")
    multicast_scouting: bool = Field(False, description="UDP multicast discovery")
    shm: bool = Field(False, description="shared memory transport")
    user: str = Field("", description="usrpwd authentication user (empty: none)")
    password: str = Field("", description="usrpwd authentication password")
    config_file: str = Field("", description="optional Zenoh JSON5 config applied first")


def build_config(cfg: ZenohConfig) -> zenoh.Config:
    conf = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()

    def put(key: str, value: object) -> None:
        conf.insert_json5(key, json.dumps(value))

    put("mode", cfg.mode)
    if cfg.mode == "router":
        put("listen/endpoints", cfg.listen or [DEFAULT_ROUTER])
        # A router links to other routers only where told to: the client default (the local router) would
        # join a router on another port to whatever router holds the default one on this host (one cell's
        # occupancy and shield commands in another's).
        peers = cfg.connect if "connect" in cfg.model_fields_set else []
        put("connect/endpoints", [e for e in peers if e not in (cfg.listen or [DEFAULT_ROUTER])])
    else:
        put("connect/endpoints", cfg.connect)
        put("listen/endpoints", cfg.listen)
        # Fail an open attempt after a second; open_session() retries, so start order does not
        # matter and a process waiting for its router still reacts to signals between attempts.
        put("connect/timeout_ms", OPEN_ATTEMPT_MS)
        put("connect/exit_on_failure", False)
    put("connect/retry", {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2})
    put("transport/link/tx/lease", cfg.lease_ms)
    # Safety messages are DROP + REAL_TIME (never throttle the producer). Zenoh's default real-time
    # queue (2 batches, drop after 1 ms full) lost 0.9 % of occupancy at 25 Hz on a CPU-starved
    # 2-core machine; 16 batches and 50 ms lost none (bench/bench_latency.py soak, deploy/README.md).
    put("transport/link/tx/queue/size/real_time", 16)
    put("transport/link/tx/queue/congestion_control/drop/wait_before_drop", 50_000)
    put("scouting/multicast/enabled", cfg.multicast_scouting)
    put("transport/shared_memory/enabled", cfg.shm)
    if cfg.user:
        put("transport/auth/usrpwd/user", cfg.user)
        put("transport/auth/usrpwd/password", cfg.password)
    return conf


def open_session(cfg: ZenohConfig, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a session, retrying until a router answers (or ``stop`` is set: then raise
    ``InterruptedError``). Close it explicitly (finalisers can hang)."""
    attempt = 0
    while True:
        try:
            session = zenoh.open(build_config(cfg))
            break
        except zenoh.ZError as exc:
            attempt += 1
            if cfg.mode == "router":
                raise
            if attempt == 1 or attempt % 10 == 0:
                log.warning("no Zenoh router at %s yet (%s); retrying", cfg.connect, exc)
            if stop is not None and stop.wait(0.2):
                raise InterruptedError("stopped while waiting for the Zenoh router") from None
    log.info("zenoh %s session %s; connect=%s listen=%s lease=%d ms",
             cfg.mode, session.info.zid(), cfg.connect, cfg.listen, cfg.lease_ms)
    return session


def safety_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for safety messages: DROP (never throttles the producer), high priority, express."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


def bulk_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for camera frames: DROP and low priority (must never delay safety traffic)."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_LOW
    )
