"""The fixed joint order of the wire contract: the paper's 13 joints.

Every array with a joint axis (pose3d, prediction, occupancy) uses exactly this order.
"""
from __future__ import annotations

JOINT_NAMES: tuple[str, ...] = (
    "head",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
    "l_hip",
    "r_hip",
    "l_knee",
    "r_knee",
    "l_ankle",
    "r_ankle",
)
NUM_JOINTS: int = len(JOINT_NAMES)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}

# Left/right pairs (indices) for mirroring augmentation and checks.
MIRROR_PAIRS: tuple[tuple[int, int], ...] = ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12))

def _mirror_index() -> tuple[int, ...]:
    idx = list(range(NUM_JOINTS))
    for a, b in MIRROR_PAIRS:
        idx[a], idx[b] = b, a
    return tuple(idx)


# The joint order with left and right exchanged: X[MIRROR_INDEX] is the mirrored labelling of X.
MIRROR_INDEX: tuple[int, ...] = _mirror_index()
