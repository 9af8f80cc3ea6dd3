"""tau_mot for the simulated stereo chain: SLU_mot calibrated on what the live motion service sees.

The shipped tau (``models/slu_mot_tau.json``) is the conformal (1 - eps_OOD) quantile of SLU_mot on
S11 windows through the *training's* input simulation (``simulate_estimated_inputs``: AR(1) noise,
exactly the reported covariance). The embedded pipeline feeds the motion service something else:
the SIMULATED 2D detector (iid per-frame pixel noise, ~4x larger by default, unreported 3-D offsets)
+ stereo triangulation. Its windows are not exchangeable with the calibration ones, so the realised
false-alarm rate there is far above eps_OOD (``make run``: ~1/3 of ticks). Conformal calibration
only holds on exchangeable data, so this module replays held-out S11 through that same chain
(virtual rig ``services.camera.rig.sim_rig``, ``services.pose2d.simulated_detector``,
``services.pose2d.stereo_pose``) and takes the quantile there.

``python -m services.motion.chain_calibration [--noise detector]`` writes
``models/slu_mot_tau_simchain.json`` (the launcher's default for the simulated pipeline, env
``HRC_MOTION_SLU_TAU``). A real camera deployment calibrates on its own recordings instead.
``bench.bench_pipeline`` uses the same functions (Table III).
"""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from services.camera.rig import calibration, sim_rig
from services.camera.simulation.replay import ReplayMotion
from services.motion.config import MotionSettings
from services.motion.learned_predictor import MODELS_DIR
from services.motion.service import pose_is_valid
from services.motion.slu_motion import (
    DEFAULT_BASIS_PATH,
    EPS_OOD,
    MotionSluScorer,
    basis_id,
    build_slu_scorer,
)
from services.motion.training.estimated_inputs import FOCAL_PX as TRAIN_FOCAL_PX
from services.motion.training.estimated_inputs import MEDIAN_SIGMA_PX as TRAIN_SIGMA_PX
from services.motion.windows import load_sequences
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.simulated_detector import KAPPA, SimulatedDetector, person_box
from services.pose2d.stereo_pose import StereoPoseEstimator
from shared.artefacts import chain_tau_path, update_manifest
from shared.codec import decode, encode
from shared.joints import NUM_JOINTS
from shared.messages import Pose3D, SimTruth
from shared.metrics import Counters
from shared.ood_threshold import OodThreshold, calibrate_threshold

log = logging.getLogger(__name__)
CAMS = ["cam0", "cam1"]
T0 = 1.7e9  # capture stamps (UNIX s) of the replay (past, so the wire check accepts them)
DEFAULT_CHAIN_TAU_PATH = chain_tau_path(DEFAULT_BASIS_PATH)  # models/slu_mot_tau_simchain.json
Noise = Literal["training", "detector"]
Stream = list[tuple[np.ndarray, list[bytes]]]  # per sequence: placed GT frames [T, 13, 3], encoded Pose3D


def training_noise_alpha(frames: np.ndarray, rig: list, margin: float) -> float:
    """Detector alpha whose median 2-D std (over joints and frames) equals the stage-4 training's
    4 px at f = 1000 px, at this rig's focal length (same angular error)."""
    target = TRAIN_SIGMA_PX * float(rig[0].K[0, 0]) / TRAIN_FOCAL_PX
    sizes = []
    for cam in rig:
        for joints in frames:
            uv, _, in_view = cam.project(joints)
            box = person_box(uv, in_view, margin)
            sizes.append(float(np.sqrt(max((box[2] - box[0]) * (box[3] - box[1]), 1.0))))
    return target / (float(np.median(KAPPA)) * float(np.median(sizes)))


class SimulatedChain:
    """The embedded pipeline's 2D + 3D stages, offline: GT joints -> SIMULATED detections -> Pose3D."""

    def __init__(self, noise: Noise = "detector", seed: int = 0) -> None:
        self.rig = sim_rig(CAMS)
        self.calib = calibration(self.rig, stamp=T0)
        p2 = Pose2DSettings(seed=seed)
        if noise == "training":  # the motion model's stage-4 input noise, iid per frame here
            probe = [ReplayMotion(s.positions, 25.0).frames[::25] for s in load_sequences(("S11",), "deployment")
                     if s.phase == 0]
            alpha = training_noise_alpha(np.concatenate(probe), self.rig, p2.box_margin)
            p2 = Pose2DSettings(seed=seed, alpha=alpha, frame_log_sigma=0.4, offset_std_m=0.0,
                                offset_frame_std_m=0.0)
        self.noise, self.pose2d = noise, p2
        self.detector = SimulatedDetector(p2, self.calib)
        self.estimator = StereoPoseEstimator(self.calib, p2, Counters())

    def pose_stream(self, frames: np.ndarray, seq_id: int, start_seq: int) -> list[bytes]:
        """Encoded Pose3D messages of one placed sequence [T, 13, 3] through the simulated 2D stage."""
        out = []
        for k, joints in enumerate(frames):
            proj = [c.project(joints) for c in self.rig]
            stamp = T0 + seq_id * 1e4 + 0.04 * k
            truth = SimTruth(seq=start_seq + k, stamp=stamp, human="h0", scenario="h36m_replay", joints=joints,
                             cams=CAMS, joints2d=np.stack([p[0] for p in proj]),
                             in_view=np.stack([p[2] for p in proj]), depth=np.stack([p[1] for p in proj]))
            tick = StereoInput(stamp=stamp, seq=start_seq + k, cams=tuple(CAMS), truth=truth)
            out.append(encode(self.estimator.estimate(tick, self.detector.detect(tick), "h0", "simulated")))
        return out

    def streams(self, subject: str, offset: int, frames_per_seq: int) -> tuple[Stream, int, int, int]:
        """Phase-0 sequences of ``subject`` placed in the cell and run through the chain:
        (streams, frames in the subject, frames used, sequences)."""
        out: Stream = []
        total = used = 0
        objs = [s for s in load_sequences((subject,), "deployment") if s.phase == 0]
        for i, s in enumerate(objs):
            total += len(s.positions)
            frames = ReplayMotion(s.positions, 25.0).frames  # root path centred at x = 2 m
            if frames_per_seq:
                frames = frames[:frames_per_seq]
            used += len(frames)
            out.append((frames, self.pose_stream(frames, offset + i, offset * 10**5 + used)))
        return out, total, used, len(objs)


def decoded_poses(msgs: list[bytes], max_joint_var_m2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Encoded Pose3D messages -> (joints [T, J, 3], covs [T, J, 3, 3], valid [T]) with the motion service's
    validity rule; an invalid pose's joints and covariances are NaN."""
    dec = [decode(Pose3D, m) for m in msgs]
    ok = np.array([pose_is_valid(m, max_joint_var_m2) for m in dec])
    nan_j, nan_c = np.full((NUM_JOINTS, 3), np.nan), np.full((NUM_JOINTS, 3, 3), np.nan)
    joints = np.stack([m.joints if v else nan_j for m, v in zip(dec, ok, strict=True)])
    covs = np.stack([m.covs if v else nan_c for m, v in zip(dec, ok, strict=True)])
    return joints, covs, ok


def all_valid_windows(joints: np.ndarray, covs: np.ndarray, ok: np.ndarray, k_in: int,
                      stride: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Every ``stride``-th K_I-window of one pose track whose poses are all valid (poses, covariances)."""
    poses, cs = [], []
    for end in range(k_in, len(ok) + 1, stride):
        if ok[end - k_in:end].all():
            poses.append(joints[end - k_in:end])
            cs.append(covs[end - k_in:end])
    return poses, cs


def window_scores(poses: list[np.ndarray], covs: list[np.ndarray], slu: MotionSluScorer) -> np.ndarray:
    """SLU_mot of all-valid windows, as the live scorer computes it (batched)."""
    if not poses:
        return np.zeros(0)
    p = torch.as_tensor(np.stack(poses), dtype=torch.float32)
    c = torch.as_tensor(np.stack(covs), dtype=torch.float32)
    return np.asarray(slu.scorer.score(p, c, torch.ones(p.shape[:2])), dtype=np.float64)


def chain_tau(seqs: Stream, slu: MotionSluScorer, max_joint_var_m2: float, stride: int,
              scorer_id: str) -> OodThreshold:
    """tau_mot as the conformal (1 - eps_OOD) quantile of SLU_mot on held-out windows through the chain
    (every ``stride``-th window whose K_I poses are all valid): the ID set the live motion service is
    exchangeable with. ``scorer_id``: the basis it is valid for (``slu_motion.basis_id``)."""
    k_in = slu.core.cfg.k_in
    poses, covs = [], []
    for _, msgs in seqs:
        p, c = all_valid_windows(*decoded_poses(msgs, max_joint_var_m2), k_in, stride)
        poses += p
        covs += c
    scores = window_scores(poses, covs, slu)
    return calibrate_threshold(scores, EPS_OOD, scorer_id=scorer_id,
                               calibration=f"S11 through the simulated 2D stage + triangulation, {len(scores)} "
                                           f"all-valid windows (stride {stride})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None, help="network SLU_mot linearises (default: the shipped f_mot)")
    ap.add_argument("--basis", type=Path, default=DEFAULT_BASIS_PATH)
    ap.add_argument("--noise", choices=["training", "detector"], default="detector",
                    help="2D noise of the chain: the pose2d service's defaults (detector) or f_mot's training noise")
    ap.add_argument("--frames-per-seq", type=int, default=300, help="first frames of each S11 sequence (0 = all)")
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_CHAIN_TAU_PATH)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(int(os.environ.get("HRC_TORCH_THREADS", "1")))
    slu = build_slu_scorer(args.model, args.basis)
    chain = SimulatedChain(args.noise, args.seed)
    seqs, _, used, n_seq = chain.streams("S11", 100, args.frames_per_seq)
    thr = chain_tau(seqs, slu, MotionSettings().max_joint_var_m2, args.stride, basis_id(args.basis))
    thr = thr.model_copy(update={"calibration": f"{thr.calibration}; noise={args.noise}, {n_seq} sequences, "
                                                f"{used} frames, pose2d seed {args.seed}"})
    thr.save(args.out)
    if args.out.parent.resolve() == MODELS_DIR.resolve():
        update_manifest([args.out])
    log.info("tau_mot = %.6g on %s -> %s (shipped training-input tau %s)", thr.tau, thr.calibration, args.out,
             f"{slu.tau.tau:.6g}" if slu.tau else "none")


if __name__ == "__main__":
    main()
