"""``python -m services.viewer [live|record|replay] ...``: the Foxglove viewer (see service.py, replay.py).

    python -m services.viewer                         # live scene on ws://127.0.0.1:8765
    python -m services.viewer record --out run.mcap   # raw wire (msgpack) to MCAP
    python -m services.viewer replay run.mcap         # the recording back on the WebSocket
"""
from __future__ import annotations

import sys

from services.viewer.config import ViewerSettings
from services.viewer.service import run
from shared.service import run_service


def main(argv: list[str]) -> int:
    if argv and argv[0] == "replay":
        from services.viewer.replay import main as replay_main

        return replay_main(argv[1:])
    if argv and argv[0] in ("live", "record"):
        argv = ["--mode", argv[0], *argv[1:]]
    return run_service("viewer", ViewerSettings, run, argv)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
