"""The settings compose hands each service are settings that service has and accepts, for the default stack
and for the real-camera override (deploy/compose.cameras.yaml): a misspelt HRC_* variable would otherwise be
refused at start (shared.config.unknown_env_vars), and a path the service reads must lie in a
volume the container mounts or in the image."""
from __future__ import annotations

import os
from pathlib import PurePosixPath

import pytest

from services.camera.config import CameraSettings
from services.motion.config import MotionSettings
from services.pose2d.config import Pose2DSettings
from services.shield.config import ShieldSettings
from services.viewer.config import ViewerSettings
from shared.config import unknown_env_vars
from shared.zenoh_session import ZenohConfig
from tests.deploy.compose_config import ROOT, compose_config

SETTINGS = {"camera": CameraSettings, "pose2d": Pose2DSettings, "motion": MotionSettings,
            "shield": ShieldSettings, "viewer": ViewerSettings}
STACKS = {"default": ("compose.yaml",), "cameras": ("compose.yaml", "deploy/compose.cameras.yaml")}
SHARED_VARIABLES = {"HRC_LOG_LEVEL"}


def _services(stack: str) -> dict:
    return compose_config(*STACKS[stack], profiles=("viewer",))["services"]


@pytest.mark.parametrize("stack", STACKS)
def test_every_hrc_variable_is_a_setting_the_service_accepts(stack: str, monkeypatch: pytest.MonkeyPatch) -> None:
    for name, svc in _services(stack).items():
        if name not in SETTINGS:
            continue
        env = {k: str(v) for k, v in (svc.get("environment") or {}).items() if k.startswith("HRC_")}
        prefix = f"HRC_{name.upper()}_"
        unknown = unknown_env_vars(SETTINGS[name], env) + unknown_env_vars(ZenohConfig, env)
        assert not unknown, f"{stack}/{name}: no such setting {unknown}"
        stray = [k for k in env if not k.startswith((prefix, "HRC_ZENOH_")) and k not in SHARED_VARIABLES]
        assert not stray, f"{stack}/{name}: variables of another service {stray}"
        for k in list(os.environ):
            if k.startswith("HRC_"):
                monkeypatch.delenv(k)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        SETTINGS[name]()  # validates every value (and the cross-field rules) as the container will
        ZenohConfig()


def test_camera_stack_reads_every_site_file_from_a_mount() -> None:
    services = _services("cameras")
    for name, svc in services.items():
        if name not in SETTINGS:
            continue
        mounts = [PurePosixPath(v["target"]) for v in svc.get("volumes", [])]
        for k, v in (svc.get("environment") or {}).items():
            if isinstance(v, str) and v.startswith("/site/"):
                assert any(PurePosixPath(v).is_relative_to(m) for m in mounts), f"{name}: {k}={v} is not in a mount"
    assert services["pose2d"]["build"]["dockerfile"] == "services/pose2d/Dockerfile.yolo"
    assert services["camera"]["environment"]["HRC_CAMERA_BACKEND"] == "devices"
    assert (ROOT / "deploy/.gitignore").read_text().split().count("site/") == 1  # site files are never committed


def test_every_documented_service_variable_is_a_setting() -> None:
    """Each HRC_<SERVICE>_* / HRC_ZENOH_* name in the docs, Dockerfiles, compose files, Makefile and code
    outside tests/ names a setting: a service refuses the others at start, so a stale name in the docs
    would stop whoever follows them. Deliberate misspellings are the ones followed by their hint."""
    import re

    suffixes = (".md", ".yaml", ".yml", ".py", ".sh", ".txt")
    files = [p for p in ROOT.rglob("*") if p.is_file() and not any(x.startswith(".") for x in p.relative_to(ROOT).parts)
             and p.relative_to(ROOT).parts[0] not in ("tests", "out") and
             (p.suffix in suffixes or p.name.startswith("Dockerfile") or p.name == "Makefile")]
    seen: dict[str, str] = {}
    for p in files:
        for m in re.finditer(r"\bHRC_[A-Z0-9_]*[A-Z0-9]\b(?! \(did you mean)", p.read_text(errors="replace")):
            seen.setdefault(m.group(0), str(p.relative_to(ROOT)))
    assert "HRC_SHIELD_ROBOT_BASE" in seen and "HRC_ZENOH_CONNECT" in seen  # the scan reads what it should
    for cls in (*SETTINGS.values(), ZenohConfig):
        bad = unknown_env_vars(cls, dict.fromkeys(seen, ""))
        assert not bad, [(b, seen[b.split()[0]]) for b in bad]
