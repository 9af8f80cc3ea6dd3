"""The runtime every service's ``__main__`` uses: flags, logging, Zenoh, liveliness, clean stop.

A service supplies its settings class and a ``run(ctx)`` function that loops until
``ctx.stop.is_set()`` and calls ``ctx.ready()`` once set up (that declares its liveliness token).
SIGINT/SIGTERM (and ``--duration``) set the stop event; the session and the token are closed in
``finally`` so an interrupted run still reports its counters."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import zenoh
from pydantic import ValidationError
from pydantic_settings import BaseSettings

from shared.config import add_flags, dump, from_args, unknown_env_vars
from shared.liveliness import declare_alive
from shared.logs import setup_logging
from shared.metrics import Counters
from shared.zenoh_session import ZenohConfig, open_session

S = TypeVar("S", bound=BaseSettings)


@dataclass
class ServiceContext(Generic[S]):
    name: str
    instance: str
    settings: S
    zenoh_cfg: ZenohConfig
    session: zenoh.Session
    log: logging.Logger
    stop: threading.Event
    counters: Counters = field(default_factory=Counters)
    token: object | None = None  # the liveliness token, once ready() declared it

    def ready(self) -> None:
        """Declare this service's liveliness token: up *and* set up (models loaded, calibration fetched,
        publishers declared). Watchers (the shield for its producer, compose's healthcheck, the fault
        bench's "back") then never take a half-started service for a working one. Idempotent."""
        if self.token is None:
            self.token = declare_alive(self.session, self.name, self.instance)
            self.log.info("ready: liveliness token declared")


def default_instance(service: str) -> str:
    host = socket.gethostname().replace(".", "-") or "host"
    return os.environ.get("HRC_INSTANCE", f"{host}-{os.getpid()}")


def parse(service: str, settings_cls: type[S], argv: Sequence[str] | None) -> tuple[S, ZenohConfig, argparse.Namespace]:
    parser = argparse.ArgumentParser(prog=f"python -m services.{service}",
                                     description=(settings_cls.__doc__ or "").strip().splitlines()[0] if settings_cls.__doc__ else None)
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--instance", default=None, help="liveliness instance name")
    parser.add_argument("--log-level", default=None)
    add_flags(parser, settings_cls)
    add_flags(parser, ZenohConfig, prefix="zenoh-")
    ns = parser.parse_args(argv)
    unknown = unknown_env_vars(settings_cls) + unknown_env_vars(ZenohConfig)
    if unknown:  # refused, not ignored: a misspelt setting would otherwise run on its default
        parser.error(f"environment variables that name no {service} or zenoh setting: {', '.join(unknown)} "
                     "(settings and their variables: --help)")
    try:
        # add_flags uses dest=prefix+name with '-' prefix chars; map zenoh ones back.
        zcfg = ZenohConfig(**{n: getattr(ns, "zenoh-" + n) for n in ZenohConfig.model_fields
                              if getattr(ns, "zenoh-" + n, None) is not None})
        settings = from_args(settings_cls, ns)
    except ValidationError as exc:  # exit 2 like any refused flag (a supervisor need not retry it)
        parser.error(f"invalid settings: {exc}")
    return settings, zcfg, ns


def run_service(service: str, settings_cls: type[S], run: Callable[[ServiceContext[S]], None],
                argv: Sequence[str] | None = None) -> int:
    """Entry point shared by ``python -m services.<name>``; returns the process exit code."""
    settings, zcfg, ns = parse(service, settings_cls, argv)
    log = setup_logging(service, ns.log_level)
    log.info("config %s", dump(settings))
    log.info("zenoh %s", dump(zcfg.model_copy(update={"password": "***" if zcfg.password else ""})))
    stop = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if ns.duration:
        threading.Timer(ns.duration, stop.set).start()
    instance = ns.instance or default_instance(service)
    try:
        session = open_session(zcfg, stop)
    except InterruptedError:
        log.info("stopped before a router was reachable")
        return 0
    ctx = ServiceContext(service, instance, settings, zcfg, session, log, stop)
    try:
        run(ctx)  # calls ctx.ready() once it is set up
        return 0
    except Exception:
        log.exception("%s failed", service)
        return 1
    finally:
        log.info("counters %s", ctx.counters.snapshot())
        if ctx.token is not None:
            try:
                ctx.token.undeclare()  # type: ignore[attr-defined]
            except Exception:  # session may already be gone; closing below is what matters
                log.debug("token undeclare failed", exc_info=True)
        session.close()
        log.info("%s stopped", service)
