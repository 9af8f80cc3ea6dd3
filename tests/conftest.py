"""Test fixtures shared by the suite: free loopback ports and a real in-process Zenoh router."""
from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router_endpoint():
    """A real Zenoh router (Python session in router mode) on a free loopback port."""
    from shared.zenoh_session import ZenohConfig, open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohConfig(mode="router", listen=[ep]))
    try:
        yield ep
    finally:
        router.close()


@pytest.fixture
def client_factory(router_endpoint):
    """Opens client sessions to the test router; closes them at the end."""
    from shared.zenoh_session import ZenohConfig, open_session

    sessions = []

    def make():
        s = open_session(ZenohConfig(connect=[router_endpoint]))
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()
