"""Shared guard of the YOLO backend tests: offline ultralytics settings, and a clean module-level
skip where ultralytics (which needs torchvision, absent from the main .venv on purpose) is missing."""
from __future__ import annotations

import os

import pytest


def require_ultralytics(what: str) -> None:
    """Call at module level before importing ultralytics-dependent code."""
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    os.environ.setdefault("YOLO_CONFIG_DIR", "/tmp/ultralytics-config")
    try:
        import torch  # noqa: F401
        import ultralytics  # noqa: F401
        from ultralytics.nn.tasks import PoseModel  # noqa: F401
    except Exception as exc:  # ImportError, or torchvision's operator registration failing
        pytest.skip(f"ultralytics not importable ({type(exc).__name__}: {exc}); install .venv-yolo "
                    f"(requirements-yolo.txt) to run the {what}", allow_module_level=True)
