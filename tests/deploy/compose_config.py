"""The compose model as compose itself resolves it (compose-go's ``config``: anchors, merges, override files)."""
from __future__ import annotations

import json
import subprocess

import pytest

from tests.conftest import ROOT

COMPOSE_GO = ROOT / ".venv/bin/docker-compose"


def compose_config(*files: str, profiles: tuple[str, ...] = ()) -> dict:
    """``docker-compose -f F1 -f F2 ... [--profile P ...] config`` as a dict; skips where compose-go is not
    installed."""
    if not COMPOSE_GO.exists():
        pytest.skip("compose-go not installed (requirements-dev.txt)")
    argv = [str(COMPOSE_GO)] + [a for f in files or ("compose.yaml",) for a in ("-f", f)]
    argv += [a for p in profiles for a in ("--profile", p)] + ["config", "--format", "json"]
    out = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)
