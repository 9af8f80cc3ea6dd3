"""The two test protocols on S5 (docs/motion_model.md, docs/notes/h36m_protocol.md §2.2).

(a) literature (HisRep/siMLPe): root removed, 22 joints predicted, 256 seeded windows per action
    (fresh RandomState(1234567890) per action, alternating draws over subactions 1/2, starts in
    [16, T-150)), MPJPE over the 32-joint assembly in mm.
(b) deployment: world coordinates (global motion restored, z up), the 13 wire joints, every S5
    window at stride 1 in both 50 -> 25 fps phases, MPJPE over the 13 joints (hips included).
The data set lacks some S5 files: 11 actions are exact, directions and sittingdown have only
subaction 2 ("approx"), discussion and waiting are missing.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import numpy as np

from shared.h36m import ACTIONS, JOINTS_22, literature_positions, load_subject
from services.motion.windows import Sequence, WindowBank, full_positions_mm, protocol_joints

Status = Literal["exact", "approx", "missing"]
TEST_SUBJECT = "S5"
LITERATURE_SEED = 1234567890
WINDOWS_PER_SUBACTION = 128
K_IN, K_PRED_LIT, K_PRED = 50, 25, 10


@dataclass(frozen=True)
class LiteratureActionWindows:
    """One action's official windows: [N, 75, 32, 3] mm (50 observed + 25 future, all 32 joints)."""

    action: str
    status: Status
    windows_mm: np.ndarray

    def inputs(self) -> np.ndarray:
        """Model inputs: observed 22 joints in metres, [N, 50, 22, 3] float32."""
        return (self.windows_mm[:, :K_IN, list(JOINTS_22)] / 1000.0).astype(np.float32)


@dataclass(frozen=True)
class DeploymentActionWindows:
    """One action's stride-1 windows (both phases) of K_I + K_P frames, 13 joints, metres."""

    action: str
    status: Status
    bank: WindowBank

    def __len__(self) -> int:
        return len(self.bank)

    def array(self) -> np.ndarray:
        """All windows [N, 60, 13, 3] float32 metres, world frame z up."""
        return self.bank.gather(np.arange(len(self.bank)))


def _status(subs: dict[int, np.ndarray]) -> Status:
    return "exact" if len(subs) == 2 else ("approx" if subs else "missing")


def literature_starts(t1: int | None, t2: int | None) -> tuple[list[int], list[int]]:
    """Official window starts for subactions 1/2 of one action (25 fps lengths; None = absent)."""
    rng = np.random.RandomState(LITERATURE_SEED)
    s1: list[int] = []
    s2: list[int] = []
    for _ in range(WINDOWS_PER_SUBACTION):
        if t1 is not None:
            s1.append(int(rng.randint(16, t1 - 150)))
        if t2 is not None:
            s2.append(int(rng.randint(16, t2 - 150)))
    return s1, s2


def literature_test_windows(data_dir: str | os.PathLike[str] | None = None) -> dict[str, LiteratureActionWindows]:
    """The seeded 256 windows per action (128 for 'approx' actions, none for 'missing')."""
    subject = load_subject(TEST_SUBJECT, data_dir)
    out: dict[str, LiteratureActionWindows] = {}
    length = K_IN + K_PRED_LIT
    for action in ACTIONS:
        subs = {k: literature_positions(subject[f"{action}_{k}"])[::2]
                for k in (1, 2) if f"{action}_{k}" in subject}
        s1, s2 = literature_starts(len(subs[1]) if 1 in subs else None,
                                   len(subs[2]) if 2 in subs else None)
        wins = [subs[1][s : s + length] for s in s1] + [subs[2][s : s + length] for s in s2]
        arr = np.stack(wins) if wins else np.zeros((0, length, 32, 3))
        out[action] = LiteratureActionWindows(action, _status(subs), arr)
    return out


def deployment_test_windows(data_dir: str | os.PathLike[str] | None = None) -> dict[str, DeploymentActionWindows]:
    """Every S5 window at stride 1, both phases, world coordinates, 13 joints."""
    subject = load_subject(TEST_SUBJECT, data_dir)
    joints = list(protocol_joints("deployment"))
    out: dict[str, DeploymentActionWindows] = {}
    for action in ACTIONS:
        seqs: list[Sequence] = []
        present: dict[int, np.ndarray] = {}
        for k in (1, 2):
            raw = subject.get(f"{action}_{k}")
            if raw is None:
                continue
            present[k] = raw
            pos = (full_positions_mm(raw, "deployment")[:, joints] / 1000.0).astype(np.float32)
            seqs += [Sequence(TEST_SUBJECT, action, k, ph, pos[ph::2]) for ph in (0, 1)]
        if seqs:
            out[action] = DeploymentActionWindows(action, _status(present), WindowBank(seqs, K_IN + K_PRED))
    return out
