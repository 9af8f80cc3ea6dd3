"""Real backend on video files: two synthetic clips written with cv2.VideoWriter, read back."""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.camera.backends import CaptureBackend
from services.camera.calibration_file import save_calibration
from services.camera.config import CameraSettings
from services.camera.rig import sim_rig
from services.camera.sources import SourceError, VideoCaptureSource
from services.camera.stream import frames_of
from shared.codec import decode, encode
from shared.messages import Frame
from shared.metrics import Counters

N_FRAMES = 6


def write_clip(path: Path, level0: int, size: tuple[int, int] = (320, 240)) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, size)
    assert w.isOpened()
    for i in range(N_FRAMES):
        img = np.full((size[1], size[0], 3), 30, np.uint8)
        img[40:200, 60:260] = level0 + 20 * i  # frame index as a grey level (robust to compression)
        w.write(img)
    w.release()


def level(img: np.ndarray) -> int:
    return int(round(float(img[100:140, 120:200].mean())))


@pytest.fixture()
def clips(tmp_path: Path) -> list[Path]:
    paths = [tmp_path / "left.avi", tmp_path / "right.avi"]
    write_clip(paths[0], 60)
    write_clip(paths[1], 70)
    return paths


def test_file_source_reads_pairs_in_order_and_loops(clips: list[Path]) -> None:
    src = VideoCaptureSource("files", [str(p) for p in clips], loop=True)
    levels = []
    for _ in range(N_FRAMES + 2):
        cap = src.read()
        assert cap is not None and len(cap.images) == 2
        levels.append((level(cap.images[0]), level(cap.images[1])))
    src.close()
    expect = [(60 + 20 * i, 70 + 20 * i) for i in range(N_FRAMES)]
    assert all(abs(a - x) <= 3 and abs(b - y) <= 3 for (a, b), (x, y) in zip(levels, expect + expect[:2]))


def test_file_source_without_loop_ends(clips: list[Path]) -> None:
    src = VideoCaptureSource("files", [str(p) for p in clips], loop=False)
    assert sum(src.read() is not None for _ in range(N_FRAMES + 3)) == N_FRAMES
    assert src.exhausted
    src.close()


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="cannot open"):
        VideoCaptureSource("files", [str(tmp_path / "nope.avi")])


def test_capture_backend_frames_and_size_check(clips: list[Path], tmp_path: Path) -> None:
    calib = tmp_path / "stereo.json"
    save_calibration(calib, sim_rig(["left", "right"], width=320, height=240))
    s = CameraSettings(backend="files", files=[str(p) for p in clips], calibration_file=str(calib))
    backend = CaptureBackend(s)
    tick = backend.capture(0, 0.04)
    assert tick is not None and tick.source == "file"
    log = logging.getLogger("test")
    frames = frames_of(tick, backend, 5, 90, Counters(), log)
    assert [c for c, _ in frames] == ["left", "right"]
    f = decode(Frame, encode(frames[1][1]))
    assert (f.seq, f.stamp, f.width, f.height, f.encoding, f.source) == (5, tick.stamp, 320, 240, "jpeg", "file")
    img = cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_COLOR)
    assert abs(level(img) - 70) <= 4
    backend.close()
    # Calibration for another image size: frames are refused and counted, not published.
    save_calibration(calib, sim_rig(["left", "right"], width=640, height=480))
    backend = CaptureBackend(s)
    tick = backend.capture(0, 0.04)
    assert tick is not None
    counters = Counters()
    assert frames_of(tick, backend, 0, 90, counters, log) == []
    assert counters.get("rejected.size_mismatch") == 2
    backend.close()


def test_settings_refuse_real_backends_without_calibration() -> None:
    with pytest.raises(ValueError, match="calibration_file"):
        CameraSettings(backend="files", files=["a.mp4", "b.mp4"])
    with pytest.raises(ValueError, match="integers"):
        CameraSettings(backend="devices", calibration_file="c.yaml", device_indices=["x"])


def test_absent_device_is_a_clear_error() -> None:
    with pytest.raises(SourceError, match="cannot open device 97"):
        VideoCaptureSource("devices", [97, 98])


def test_settings_refuse_an_unknown_scenario() -> None:
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        CameraSettings(scenario="nope")
    assert CameraSettings(scenario="two_person").scenario == "two_person"
