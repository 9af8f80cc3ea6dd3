"""Replay of a recorded Human3.6M motion placed in the cell (the simulator's realistic mode).

The sequence (``shared.h36m.load_world_sequence``: [T, 13, 3] m, z up, 25 fps) is rotated by
``yaw`` about z and moved so the centre of its root path sits at ``place_xy``. It plays forwards
then backwards (ping-pong) so the loop has no teleport, which a real person cannot do and a motion
model would rightly call OOD. Between frames joints are interpolated linearly.
"""
from __future__ import annotations

import math

import numpy as np

from services.camera.simulation.human import rot_z
from shared.joints import JOINT_INDEX

_HIPS = [JOINT_INDEX["l_hip"], JOINT_INDEX["r_hip"]]


class ReplayMotion:
    """:meth:`pose_at` (t s) -> [13, 3] m of a recorded sequence, looped ping-pong."""

    def __init__(self, frames: np.ndarray, fps: float, place_xy: tuple[float, float] = (2.0, 0.0),
                 yaw: float = 0.0, name: str = "h36m", time_offset_s: float = 0.0) -> None:
        frames = np.asarray(frames, dtype=np.float64)
        if frames.ndim != 3 or frames.shape[1:] != (13, 3) or frames.shape[0] < 2:
            raise ValueError(f"replay needs [T>=2, 13, 3] joints, got {frames.shape}")
        if not np.isfinite(frames).all():
            raise ValueError("replay sequence contains NaN/Inf")
        root = frames[:, _HIPS, :2].mean(axis=1)
        centre = 0.5 * (root.min(axis=0) + root.max(axis=0))
        r = rot_z(yaw)
        placed = (frames - np.array([centre[0], centre[1], 0.0])) @ r.T
        placed[..., :2] += np.asarray(place_xy, float)
        self.frames = placed
        self.fps = float(fps)
        self.name = name
        self.time_offset = time_offset_s
        self.period = 2.0 * (len(placed) - 1) / self.fps

    def pose_at(self, t: float) -> np.ndarray:
        n = len(self.frames) - 1
        x = ((t - self.time_offset) * self.fps) % (2 * n)
        if x > n:
            x = 2 * n - x
        i = min(int(math.floor(x)), n - 1)
        w = x - i
        return (1.0 - w) * self.frames[i] + w * self.frames[i + 1]


def load_h36m_motion(data_dir: str, subject: str, action: str, subaction: int,
                     place_xy: tuple[float, float], yaw: float) -> ReplayMotion:
    """Load one H3.6M sequence through ``shared.h36m`` and place it in the cell."""
    from shared.h36m import load_world_sequence  # lazy: only the replay mode needs the data set

    seq = load_world_sequence(subject, action, subaction, fps=25, data_dir=data_dir)
    return ReplayMotion(seq, 25.0, place_xy, yaw, name=f"h36m:{subject}/{action}_{subaction}")
