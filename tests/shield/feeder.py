"""Test producer: announces itself as 'motion' and publishes a far, still person at 25 Hz until killed.

Run as ``python -m tests.shield.feeder <endpoint> <x>`` by the integration test, which SIGKILLs it
to reproduce "kill -9 of the motion process"."""
from __future__ import annotations

import sys
import time

from shared import keys
from shared.codec import encode
from shared.liveliness import declare_alive
from shared.zenoh_session import ZenohConfig, open_session, safety_publisher
from tests.shield.factory import person_occupancy


def main(endpoint: str, x: float) -> None:
    session = open_session(ZenohConfig(connect=[endpoint]))
    token = declare_alive(session, "motion", "feeder")  # keep a reference: a dropped token is undeclared
    pub = safety_publisher(session, keys.occupancy("h0"))
    seq = 0
    t0 = time.monotonic()
    while True:
        pub.put(encode(person_occupancy(x, seq=seq)))
        seq += 1
        time.sleep(max(0.0, t0 + seq * 0.04 - time.monotonic()))
    token.undeclare()  # unreachable: the test kills this process


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]))
