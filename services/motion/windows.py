"""Per-protocol 25 fps position sequences and windows (K_I + K_P frames) from H3.6M.

Two coordinate conventions (docs/motion_model.md): ``literature`` = root removed, 22 joints
(HisRep/siMLPe); ``deployment`` = world coordinates, z up, 13 wire joints.
All arrays are float32 metres [T, J, 3].
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np

from shared.h36m import JOINTS_13, JOINTS_22, literature_positions, load_subject, world_positions

Protocol = Literal["literature", "deployment"]


@dataclass(frozen=True)
class Sequence:
    """One 25 fps sequence of one phase."""

    subject: str
    action: str
    subaction: int
    phase: int
    positions: np.ndarray  # [T, J, 3] float32 metres


def full_positions_mm(raw: np.ndarray, protocol: Protocol) -> np.ndarray:
    """All 32 joints at 50 fps, mm, in the protocol's coordinates."""
    if protocol == "literature":
        return literature_positions(raw)
    return world_positions(raw) * 1000.0


def protocol_joints(protocol: Protocol) -> tuple[int, ...]:
    return JOINTS_22 if protocol == "literature" else JOINTS_13


def load_sequences(
    subjects: tuple[str, ...] | list[str],
    protocol: Protocol,
    phases: tuple[int, ...] = (0, 1),
    data_dir: str | os.PathLike[str] | None = None,
) -> list[Sequence]:
    """Every sequence of the subjects, downsampled 50 -> 25 fps at each phase."""
    joints = list(protocol_joints(protocol))
    out: list[Sequence] = []
    for subject in subjects:
        for key, raw in sorted(load_subject(subject, data_dir).items()):
            action, sub = key.rsplit("_", 1)
            pos = (full_positions_mm(raw, protocol)[:, joints] / 1000.0).astype(np.float32)
            for phase in phases:
                out.append(Sequence(subject, action, int(sub), phase, pos[phase::2]))
    return out


class WindowBank:
    """All stride-1 windows of a list of sequences, gathered lazily from one flat array."""

    def __init__(self, sequences: list[Sequence], length: int) -> None:
        self.length = length
        self.data = np.concatenate([s.positions for s in sequences], 0)
        starts: list[np.ndarray] = []
        offset = 0
        for s in sequences:
            n = s.positions.shape[0] - length + 1
            if n > 0:
                starts.append(offset + np.arange(n))
            offset += s.positions.shape[0]
        self.starts = np.concatenate(starts).astype(np.int64)

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def gather(self, index: np.ndarray) -> np.ndarray:
        """Windows [len(index), length, J, 3] for window indices."""
        frames = self.starts[index][:, None] + np.arange(self.length)[None, :]
        return self.data[frames]
