"""The settings compose hands each service are settings that service has and accepts, for the default stack
and for the real-camera override (deploy/compose.cameras.yaml): a misspelt HRC_* variable would otherwise be
ignored without a word (the settings ignore unknown variables), and a path the service reads must lie in a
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
from shared.zenoh_session import ZenohConfig
from tests.deploy.compose_config import ROOT, compose_config

SETTINGS = {"camera": CameraSettings, "pose2d": Pose2DSettings, "motion": MotionSettings,
            "shield": ShieldSettings, "viewer": ViewerSettings}
STACKS = {"default": ("compose.yaml",), "cameras": ("compose.yaml", "deploy/compose.cameras.yaml")}
SHARED_VARIABLES = {"HRC_LOG_LEVEL"}


def _services(stack: str) -> dict:
    return compose_config(*STACKS[stack], profiles=("viewer",))["services"]


def _unknown(env: dict[str, str], prefix: str, settings: type) -> list[str]:
    fields = {n.upper() for n in settings.model_fields}
    return [k for k in env if k.startswith(prefix) and k[len(prefix):] not in fields]


@pytest.mark.parametrize("stack", STACKS)
def test_every_hrc_variable_is_a_setting_the_service_accepts(stack: str, monkeypatch: pytest.MonkeyPatch) -> None:
    for name, svc in _services(stack).items():
        if name not in SETTINGS:
            continue
        env = {k: str(v) for k, v in (svc.get("environment") or {}).items() if k.startswith("HRC_")}
        prefix = f"HRC_{name.upper()}_"
        unknown = _unknown(env, prefix, SETTINGS[name]) + _unknown(env, "HRC_ZENOH_", ZenohConfig)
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
