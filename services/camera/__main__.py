"""``python -m services.camera``: the camera service (simulated stereo scene or real cameras)."""
from __future__ import annotations

from services.camera.config import CameraSettings
from services.camera.stream import run
from shared.service import run_service

if __name__ == "__main__":
    raise SystemExit(run_service("camera", CameraSettings, run))
