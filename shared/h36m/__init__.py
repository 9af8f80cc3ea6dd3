"""Human3.6M (exp-map) loading, forward kinematics and global motion restore.

Shared because the motion model trains on it and the camera simulator replays it
(``load_world_sequence``). Protocol facts: docs/notes/h36m_protocol.md.
"""
from shared.h36m.dataset import (
    ACTIONS,
    ENV_VAR,
    TEST_SUBJECTS,
    TRAIN_SUBJECTS,
    VALID_SUBJECTS,
    H36MDataMissingError,
    data_available,
    downsample,
    load_raw,
    load_subject,
    resolve_data_dir,
    verify_manifest,
)
from shared.h36m.fk import expmap_to_rotmat, forward_kinematics, literature_positions
from shared.h36m.skeleton import JOINTS_13, JOINTS_22
from shared.h36m.world import load_world_sequence, world_positions

__all__ = [
    "ACTIONS", "ENV_VAR", "TEST_SUBJECTS", "TRAIN_SUBJECTS", "VALID_SUBJECTS",
    "H36MDataMissingError", "JOINTS_13", "JOINTS_22", "data_available", "downsample",
    "expmap_to_rotmat", "forward_kinematics", "literature_positions", "load_raw",
    "load_subject", "load_world_sequence", "resolve_data_dir", "verify_manifest",
    "world_positions",
]
