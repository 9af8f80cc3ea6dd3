"""Key expressions of the wire contract (one fact per chunk, so ``*`` works)."""
from __future__ import annotations

import re

ROOT = "hrc"
_CHUNK = re.compile(r"[A-Za-z0-9_\-.]+")


def _chunk(name: str, what: str) -> str:
    if not _CHUNK.fullmatch(name):
        raise ValueError(f"{what} {name!r} must match {_CHUNK.pattern} (no '/', '*', '$', '@')")
    return name


def is_id(name: str) -> bool:
    """Whether ``name`` can be an id chunk of a key (camera, human, robot, service)."""
    return bool(_CHUNK.fullmatch(name))


def camera_frame(cam: str) -> str:
    return f"{ROOT}/camera/{_chunk(cam, 'camera id')}/frame"


def sim_truth(human: str) -> str:
    """Simulator ground truth (evaluation only; a real deployment has no such key)."""
    return f"{ROOT}/sim/{_chunk(human, 'human id')}/truth"


CALIBRATION = f"{ROOT}/config/calibration"


def pose3d(human: str) -> str:
    return f"{ROOT}/pose/{_chunk(human, 'human id')}/pose3d"


def prediction(human: str) -> str:
    return f"{ROOT}/motion/{_chunk(human, 'human id')}/prediction"


def occupancy(human: str) -> str:
    return f"{ROOT}/occupancy/{_chunk(human, 'human id')}"


def shield_command(robot: str) -> str:
    return f"{ROOT}/shield/{_chunk(robot, 'robot id')}/command"


def shield_status(robot: str) -> str:
    return f"{ROOT}/shield/{_chunk(robot, 'robot id')}/status"


def alive(service: str, instance: str) -> str:
    return f"{ROOT}/alive/{_chunk(service, 'service')}/{_chunk(instance, 'instance')}"


# Who is in the cell at a capture stamp (Roster): each pose2d instance's, and motion's relay for the shield.
ALL_POSE_ROSTERS = f"{ROOT}/roster/pose3d/*"
OCCUPANCY_ROSTER = f"{ROOT}/roster/occupancy"


def pose_roster(instance: str) -> str:
    """The roster of one pose2d instance (its liveliness instance name): several instances, several keys."""
    return f"{ROOT}/roster/pose3d/{_chunk(instance, 'instance')}"

ALL_FRAMES = f"{ROOT}/camera/*/frame"
ALL_SIM_TRUTH = f"{ROOT}/sim/*/truth"
ALL_POSE3D = f"{ROOT}/pose/*/pose3d"
ALL_OCCUPANCY = f"{ROOT}/occupancy/**"
ALL_ALIVE = f"{ROOT}/alive/**"


def chunk(key: str, index: int) -> str:
    """The ``index``-th '/'-chunk of a concrete key (e.g. the human id of an occupancy key)."""
    return str(key).split("/")[index]


# Occupancy.flags value: the motion service produced this tick without any pose3d (its watchdog
# fired: camera/pose2d silent or cut off). A consumer treats it as missing data (the shield stops).
INPUT_MISSING = "input_missing"

# Occupancy.flags / ShieldStatus.flags value: the online conformal monitor (services/motion/aci.py) sees
# more misses of the published conformal sets than their epsilon. Advisory: the sets are unchanged.
ACI_DRIFT = "aci_drift"
