"""``python -m services.shield``: the speed-and-separation shield (see services/shield/service.py)."""
from __future__ import annotations

from services.shield.config import ShieldSettings
from services.shield.service import run
from shared.service import run_service

if __name__ == "__main__":
    raise SystemExit(run_service("shield", ShieldSettings, run))
