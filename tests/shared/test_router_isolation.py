"""A router joins other routers only where it is told to (two cells on one host must not cross-talk)."""
from __future__ import annotations

import threading
import time

import pytest

import shared.zenoh_session as zs
from shared.zenoh_session import ZenohConfig, open_session
from tests.conftest import free_port


def _delivers(from_ep: str, to_ep: str) -> bool:
    """Does a put through the router at ``from_ep`` reach a subscriber on the router at ``to_ep``?"""
    got = threading.Event()
    sub_s = open_session(ZenohConfig(connect=[to_ep]))
    pub_s = open_session(ZenohConfig(connect=[from_ep]))
    try:
        sub = sub_s.declare_subscriber("hrc/shield/panda/command", lambda _s: got.set())
        deadline = time.monotonic() + 3.0
        while not got.is_set() and time.monotonic() < deadline:
            pub_s.put("hrc/shield/panda/command", b"x")
            got.wait(0.1)
        sub.undeclare()
        return got.is_set()
    finally:
        pub_s.close()
        sub_s.close()


def test_a_router_does_not_join_the_default_router_unless_told(monkeypatch: pytest.MonkeyPatch) -> None:
    cell_a = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setattr(zs, "DEFAULT_ROUTER", cell_a)  # cell A's router holds the default endpoint
    a = open_session(ZenohConfig(mode="router", listen=[cell_a], connect=[]))
    cell_b, linked = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    b = open_session(ZenohConfig(mode="router", listen=[cell_b]))  # no connect given
    c = open_session(ZenohConfig(mode="router", listen=[linked], connect=[cell_a]))  # told to join A
    try:
        time.sleep(0.5)
        assert _delivers(linked, cell_a)  # the check can see a link
        assert not _delivers(cell_b, cell_a)
    finally:
        for s in (c, b, a):
            s.close()
