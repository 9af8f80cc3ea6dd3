"""Simulator ground truth of one person and tick: 3D joints, their pixels in every camera
(distortion applied by cv2.projectPoints), in-view mask and depth."""
from __future__ import annotations

import numpy as np

from services.camera.rig import PinholeCamera
from shared.messages import SimTruth


def sim_truth(human: str, scenario: str, joints: np.ndarray, cameras: list[PinholeCamera], seq: int,
              stamp: float) -> SimTruth:
    uv, z, vis = zip(*(c.project(joints) for c in cameras))
    return SimTruth(seq=seq, stamp=stamp, human=human, scenario=scenario, joints=np.asarray(joints, float),
                    cams=[c.cam for c in cameras], joints2d=np.stack(uv), in_view=np.stack(vis),
                    depth=np.stack(z))
