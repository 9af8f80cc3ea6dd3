"""Intel RealSense D435i source (optional extra: ``pip install pyrealsense2``, Debian ``libusb-1.0-0``).

Colour and depth streams at the same size and rate, depth aligned to colour (``rs.align``), depth in
metres (raw units x the device's depth scale, 0 = no data), the colour camera's intrinsics as an
OpenCV camera model (world extrinsics come from the calibration file, as for the other sources).
pyrealsense2 is imported when a source is opened, so nothing else needs it; without it the error says
how to install it. The depth path itself (services/pose2d/depth_pose.py) works on plain numpy arrays
and is tested without a camera.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


class RealSenseUnavailable(RuntimeError):
    """pyrealsense2 is not installed, or no device could be started."""


@dataclass(frozen=True)
class RgbdFrame:
    stamp: float  # UNIX s (host time at arrival; the device's own clock is in the frame metadata)
    color: np.ndarray  # HxWx3 BGR uint8
    depth_m: np.ndarray  # HxW float32 metres, aligned to colour, 0 = no data
    K: np.ndarray  # [3, 3] colour intrinsics
    dist: np.ndarray  # [5] colour distortion (Brown-Conrady; ~0 on the D435i colour stream)


class RealSenseSource:
    """One D435i: ``read()`` returns the next aligned RGB-D frame (None on a timeout)."""

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30, serial: str = "") -> None:
        try:
            import pyrealsense2 as rs  # type: ignore[import-not-found]
        except ImportError as exc:
            raise RealSenseUnavailable(f"pyrealsense2 is not installed ({exc}): pip install pyrealsense2 "
                                       "(and apt-get install libusb-1.0-0) to use a RealSense camera") from None
        self.rs = rs
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.bgr8, fps)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        self.pipe = rs.pipeline()
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as exc:
            raise RealSenseUnavailable(f"cannot start the RealSense pipeline: {exc}") from None
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs.align(rs.stream.color)
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
        self.dist = np.asarray(list(intr.coeffs)[:5], float)
        log.info("RealSense started: %dx%d@%d, depth scale %.6f m", width, height, fps, self.depth_scale)

    def read(self, timeout_ms: int = 1000) -> RgbdFrame | None:
        ok, frames = self.pipe.try_wait_for_frames(timeout_ms)
        if not ok:
            return None
        stamp = time.time()
        frames = self.align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            return None
        d = np.asanyarray(depth.get_data()).astype(np.float32) * self.depth_scale
        return RgbdFrame(stamp, np.asanyarray(color.get_data()).copy(), d, self.K, self.dist)

    def close(self) -> None:
        self.pipe.stop()
