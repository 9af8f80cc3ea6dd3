"""The 32-joint H3.6M skeleton of the exp-map data set and the joint subsets we use.

Offsets (mm) and parents are the Martinez et al. (CVPR 2017) skeleton, tabulated in
docs/notes/h36m_protocol.md §2.2. H3.6M "R" joints are on the negative-x side of the
local skeleton frame (y up, toes along +z), i.e. anatomically right.
"""
from __future__ import annotations

import numpy as np

NUM_H36M_JOINTS: int = 32

PARENTS: tuple[int, ...] = (
    -1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14,
    12, 16, 17, 18, 19, 20, 19, 22, 12, 24, 25, 26, 27, 28, 27, 30,
)

OFFSETS_MM: np.ndarray = np.array(
    [
        [0.0, 0.0, 0.0],
        [-132.948591, 0.0, 0.0],
        [0.0, -442.894612, 0.0],
        [0.0, -454.206447, 0.0],
        [0.0, 0.0, 162.767078],
        [0.0, 0.0, 74.999437],
        [132.948826, 0.0, 0.0],
        [0.0, -442.894413, 0.0],
        [0.0, -454.206590, 0.0],
        [0.0, 0.0, 162.767426],
        [0.0, 0.0, 74.999948],
        [0.0, 0.1, 0.0],
        [0.0, 233.383263, 0.0],
        [0.0, 257.077681, 0.0],
        [0.0, 121.134938, 0.0],
        [0.0, 115.002227, 0.0],
        [0.0, 257.077681, 0.0],
        [0.0, 151.034226, 0.0],
        [0.0, 278.882773, 0.0],
        [0.0, 251.733451, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 99.999627],
        [0.0, 100.000188, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 257.077681, 0.0],
        [0.0, 151.031437, 0.0],
        [0.0, 278.892924, 0.0],
        [0.0, 251.728680, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 99.999888],
        [0.0, 137.499922, 0.0],
        [0.0, 0.0, 0.0],
    ]
)

# Literature protocol (HisRep / siMLPe): the 22 joints the network sees and predicts.
JOINTS_22: tuple[int, ...] = (
    2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 15, 17, 18, 19, 21, 22, 25, 26, 27, 29, 30,
)
# Joints that never move once the root is removed: taken from ground truth in the metric.
FIXED_JOINTS: tuple[int, ...] = (0, 1, 6, 11)
# Duplicate joints copied from the *predicted* joint (h36m_protocol.md §2.2): dup -> source.
DUPLICATE_JOINTS: dict[int, int] = {16: 13, 20: 19, 23: 22, 24: 13, 28: 27, 31: 30}

# The wire's 13 joints (shared/joints.py order) as H3.6M indices (h36m_protocol.md §2.3):
# head top, L/R shoulder, L/R elbow, L/R wrist, L/R hip, L/R knee, L/R ankle.
JOINTS_13: tuple[int, ...] = (15, 17, 25, 18, 26, 19, 27, 6, 1, 7, 2, 8, 3)
