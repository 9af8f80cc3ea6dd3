"""Valid wire messages for the viewer tests (a standing person, a two-camera rig, a status)."""
from __future__ import annotations

import time

import cv2
import numpy as np

from shared.body import PART_JOINTS, PART_NAMES, part_radii
from shared.joints import NUM_JOINTS
from shared.messages import Calibration, CameraModel, Frame, Occupancy, Pose3D, ShieldCommand, ShieldStatus
from shared.reachability import iso13855_radii

STEPS = 10
T_OFFSETS = np.arange(STEPS + 1) * 0.04
RNG = np.random.default_rng(3)
JOINTS = np.array([[2.0, 0.0, 1.65], [2.0, 0.2, 1.45], [2.0, -0.2, 1.45], [2.0, 0.25, 1.15], [2.0, -0.25, 1.15],
                   [2.0, 0.27, 0.9], [2.0, -0.27, 0.9], [2.0, 0.1, 0.95], [2.0, -0.1, 0.95], [2.0, 0.1, 0.5],
                   [2.0, -0.1, 0.5], [2.0, 0.1, 0.08], [2.0, -0.1, 0.08]])


def look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``: R, t."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return r, -r @ eye


def calibration(dist: bool = False) -> Calibration:
    cams = []
    for name, eye in (("cam0", [5.0, 1.5, 2.4]), ("cam1", [5.0, -1.5, 2.4])):
        r, t = look_at(np.array(eye), np.array([2.0, 0.0, 1.0]))
        k = np.array([[470.0, 0, 320], [0, 470.0, 240], [0, 0, 1]])
        d = np.array([-0.05, 0.01, 0.0, 0.0, 0.0]) if dist else np.zeros(5)
        cams.append(CameraModel(cam=name, width=640, height=480, K=k, dist=d, R=r, t=t))
    return Calibration(stamp=time.time(), cameras=cams)


def frame(cam: str = "cam0", seq: int = 0) -> Frame:
    img = np.zeros((48, 64, 3), np.uint8)
    img[:, : 8 + seq % 50] = 200
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return Frame(seq=seq, stamp=time.time(), cam=cam, width=64, height=48, encoding="jpeg", data=buf.tobytes())


def pose(seq: int = 0, human: str = "h0", ood: bool = False) -> Pose3D:
    covs = np.broadcast_to(np.eye(3) * 1e-4, (NUM_JOINTS, 3, 3)).copy()
    return Pose3D(seq=seq, stamp=time.time(), human=human, joints=JOINTS + 0.01 * seq, covs=covs, ood=ood,
                  source="simulated")


def occupancy(seq: int = 0, human: str = "h0", valid: np.ndarray | None = None) -> Occupancy:
    centers = np.broadcast_to(JOINTS, (STEPS + 1, NUM_JOINTS, 3)).copy()
    radii = iso13855_radii(T_OFFSETS, np.full(NUM_JOINTS, 0.05) + 0.01 * RNG.random(NUM_JOINTS), 1.6)
    return Occupancy(seq=seq, stamp=time.time(), human=human, mode="iso13855", model_id="test", v_max=1.6,
                     t_offsets=T_OFFSETS, centers=centers, radii=radii,
                     valid=np.ones(STEPS + 1, bool) if valid is None else valid, parts=PART_NAMES,
                     part_joints=PART_JOINTS, part_radii=part_radii(radii))


def status(state: str = "SLOW", seq: int = 0) -> ShieldStatus:
    a = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.6]])
    b = np.array([[0.0, 0.0, 0.6], [0.4, 0.0, 0.9]])
    return ShieldStatus(seq=seq, stamp=time.time(), robot="panda", state=state, reason="approach: test",
                        data_age_s=0.03, min_separation_m=0.3, link_a=a, link_b=b, link_r=np.array([0.1, 0.08]),
                        cycle_ms_p50=1.0, cycle_ms_p99=2.0, counters={"x": 1}, humans=["h0"])


def command(state: str = "SLOW", seq: int = 0) -> ShieldCommand:
    now = time.time()
    return ShieldCommand(seq=seq, stamp=now, robot="panda", state=state, speed_override=0.5, reason="approach",
                         valid_until=now + 0.03, plan_t=np.zeros(0), plan_q=np.zeros((0, 0)))
