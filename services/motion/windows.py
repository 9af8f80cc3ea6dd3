"""Per-protocol 25 fps position sequences and windows (K_I + K_P frames) from H3.6M.

Two coordinate conventions (docs/motion_model.md): ``literature`` = root removed, 22 joints
(HisRep/siMLPe); ``deployment`` = world coordinates, z up, 13 wire joints.
All arrays are float32 metres [T, J, 3].
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from shared.h36m import (
    JOINTS_13, JOINTS_22, literature_positions, load_subject, resolve_data_dir, world_positions,
)

log = logging.getLogger(__name__)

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


_CACHE_VERSION = 1
_CACHE_DIR = Path(__file__).resolve().parents[2] / "runs" / "cache"


def _subject_positions(
    subject: str, protocol: Protocol, data_dir: str | os.PathLike[str] | None
) -> dict[str, np.ndarray]:
    """{key: [T50, J, 3] float32 m} for one subject, cached under runs/cache (git-ignored).

    The world restore integrates 50 fps root increments in Python (≈ 10 s per subject);
    the cache is keyed by the source file's size and mtime and a code version.
    """
    src = resolve_data_dir(data_dir) / f"{subject}.npz"
    stat = src.stat()
    tag = f"v{_CACHE_VERSION}_{protocol}_{subject}_{stat.st_size}_{int(stat.st_mtime)}"
    path = _CACHE_DIR / f"{tag}.npz"
    if path.is_file():
        with np.load(path) as npz:
            return {k: npz[k] for k in npz.files}
    joints = list(protocol_joints(protocol))
    out = {
        key: (full_positions_mm(raw, protocol)[:, joints] / 1000.0).astype(np.float32)
        for key, raw in load_subject(subject, data_dir).items()
    }
    try:
        _CACHE_DIR.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **out)
        tmp.replace(path)
    except OSError as exc:  # read-only checkout: work without the cache
        log.warning("cannot write cache %s: %s", path, exc)
    return out


def load_sequences(
    subjects: tuple[str, ...] | list[str],
    protocol: Protocol,
    phases: tuple[int, ...] = (0, 1),
    data_dir: str | os.PathLike[str] | None = None,
) -> list[Sequence]:
    """Every sequence of the subjects, downsampled 50 -> 25 fps at each phase."""
    out: list[Sequence] = []
    for subject in subjects:
        for key, pos in sorted(_subject_positions(subject, protocol, data_dir).items()):
            action, sub = key.rsplit("_", 1)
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
