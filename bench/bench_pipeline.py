"""bench-pipeline: the paper's Table III (Algorithm 1 under OOD) + motion-service latency.

Algorithm 1 (services.motion.pipeline.Algorithm1, with SLU_mot and its calibrated tau_mot) runs over
S5 (deployment protocol: world frame, z up, 13 joints, 25 fps) replayed in the simulated cell:
virtual two-camera rig (services.camera.rig), SIMULATED 2D detector with its seeded OOD events at
the calibrated rate eps_OOD = 5 % (services.pose2d.simulated_detector), uncertainty-aware
triangulation (services.pose2d.stereo_pose). The pose stream is computed once and replayed for
N_req in {3, 10, 50}. Metrics per N_req over the ticks with a full pose buffer:
H invalid = last N_req validity flags not all 1; motion valid = new prediction accepted (ID and the
N_req flags); MPJPE (mm) of accepted predictions against the true future of all 13 joints, K_P steps.
Latency: the motion service's per-tick path in process (decode pose3d -> validity -> Algorithm 1
with SLU_mot -> ISO occupancy + prediction messages -> encode), one thread, transport excluded.
``python -m bench.bench_pipeline [--frames-per-seq 300]``: S5 is subsampled (first frames of each
sequence, phase 0) to stay within a few minutes; the printout says how much.

2D noise (``--noise training``, default): the simulated detector is set to the noise f_mot's stage-4
training used (services/motion/training/estimated_inputs.py): median 2-D std 4 px at f = 1000 px, i.e.
the same angular error at this rig's focal length, log-normal spread 0.4, no unreported 3-D offset
(training noise is exactly the reported covariance). Remaining differences: the detector's noise is
iid per frame (training: AR(1), rho 0.7-0.9) and scaled per joint by COCO OKS constants (training:
x1.5 at wrists/ankles). ``--noise detector`` keeps the detector's own defaults (~4x larger).
Algorithm 1 runs with the documented ``hold_last_pose`` deviation (pipeline.py) unless ``--strict``.
The chain and its tau_mot calibration on S11 are services/motion/chain_calibration.py (which also writes
the artefact the launcher gives the live simulated pipeline, at the detector's default noise).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from services.motion.chain_calibration import SimulatedChain, chain_tau
from services.motion.config import MotionSettings
from services.motion.iso13855 import Iso13855Sets
from services.motion.learned_predictor import (
    DEFAULT_MODEL_PATH,
    LearnedPredictor,
    load_model,
)
from services.motion.occupancy_builder import occupancy_message
from services.motion.pipeline import Algorithm1
from services.motion.service import pose_is_valid
from services.motion.slu_motion import (
    DEFAULT_BASIS_PATH,
    EPS_OOD,
    basis_id,
    build_slu_scorer,
)
from shared.codec import decode, encode
from shared.joints import NUM_JOINTS
from shared.messages import MotionPrediction, Pose3D

RESULTS = Path(__file__).resolve().parent / "results" / "pipeline.json"
PAPER = {3: (9.45, 85.48, 53.56), 10: (11.72, 82.10, 53.13), 50: (14.75, 75.29, 52.22)}


def run_nreq(n_req: int, seqs: list[tuple[np.ndarray, list[bytes]]], predictor: LearnedPredictor, slu, tau: float,
             settings: MotionSettings, timing: bool) -> dict[str, object]:
    k_pred = predictor.k_pred
    iso = Iso13855Sets(settings.v_max, k_pred, settings.dt, chi2_level=settings.meas_chi2_level,
                       r_min=settings.meas_radius_min_m, max_anchor_age_s=settings.max_anchor_age_s)
    ticks = h_invalid = accepted = pose_invalid = slu_ood = 0
    errs: list[float] = []
    held = 0
    lat: list[float] = []
    lat_pred: list[float] = []
    for frames, msgs in seqs:
        alg = Algorithm1(predictor, n_req, slu=slu, tau_mot=tau, hold_last_pose=settings.hold_last_pose,
                         hold_cov_m2=settings.hold_cov_m2)
        anchor = None
        for k, raw in enumerate(msgs):
            t0 = time.perf_counter()
            msg = decode(Pose3D, raw)
            valid = pose_is_valid(msg, settings.max_joint_var_m2)
            if valid:
                anchor = iso.anchor(msg.joints, msg.covs, msg.stamp)
            res = alg.step(msg.joints, msg.covs, valid)
            sets = iso.sets(msg.stamp, anchor, NUM_JOINTS)
            occ = encode(occupancy_message("h0", k, msg.stamp, sets, mode="iso13855", v_max=settings.v_max,
                                           model_id="iso13855", ood=not (res.pose_valid and not res.motion_ood)))
            vs = res.valid
            pred = encode(MotionPrediction(
                seq=k, stamp=msg.stamp, human="h0", dt=settings.dt,
                means=np.where(vs[:, None, None], res.means, 0.0), covs=np.where(vs[:, None, None, None], res.covs, 0.0),
                valid=vs, accepted=res.accepted, pose_valid=res.pose_valid, motion_ood=res.motion_ood,
                ood_score=res.score if res.score is not None and math.isfinite(res.score) else None,
                predictor=predictor.name))
            if timing:
                lat.append(1e3 * (time.perf_counter() - t0))
                if res.predicted:
                    lat_pred.append(lat[-1])
            del occ, pred
            pose_invalid += not valid
            if not res.predicted:
                continue
            ticks += 1
            h_invalid += not bool(alg.v[-n_req:].all())
            slu_ood += res.motion_ood
            if res.accepted and k + k_pred < len(frames):
                accepted += 1
                errs.append(float(np.linalg.norm(res.means - frames[k + 1:k + 1 + k_pred], axis=-1).mean() * 1e3))
            elif res.accepted:
                accepted += 1
        held += alg.held
    out: dict[str, object] = {
        "h_invalid_pct": 100.0 * h_invalid / ticks, "motion_valid_pct": 100.0 * accepted / ticks,
        "mpjpe_mm": float(np.mean(errs)) if errs else float("nan"), "ticks": ticks,
        "pose_invalid_pct": 100.0 * pose_invalid / sum(len(m) for _, m in seqs),
        "slu_mot_ood_pct": 100.0 * slu_ood / ticks, "held_pose_ticks": held,
        "paper": dict(zip(("h_invalid_pct", "motion_valid_pct", "mpjpe_mm"), PAPER[n_req])),
    }
    if timing:
        out["latency_ms"] = lat
        out["latency_predicting_ms"] = lat_pred
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path(os.environ.get("HRC_MOTION_MODEL_PATH") or DEFAULT_MODEL_PATH))
    ap.add_argument("--basis", type=Path, default=DEFAULT_BASIS_PATH)
    ap.add_argument("--frames-per-seq", type=int, default=300, help="first frames of each S5 sequence (0 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", choices=["training", "detector"], default="training",
                    help="2D noise: the motion model's stage-4 training noise, or the detector's defaults")
    ap.add_argument("--strict", action="store_true", help="the paper's strict line 10 (no hold_last_pose)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    slu = build_slu_scorer(args.model, args.basis)
    if slu.tau is None:
        raise SystemExit(f"no calibrated tau next to {args.basis}: run python -m services.motion.slu_motion calibrate")
    tau = slu.tau.tau
    predictor = LearnedPredictor(load_model(args.model), name=f"dct_former:{args.model.stem}")
    settings = MotionSettings(hold_last_pose=not args.strict)
    chain = SimulatedChain(args.noise, args.seed)
    p2 = chain.pose2d
    cal_seqs, _, cal_used, _ = chain.streams("S11", 100, args.frames_per_seq)
    thr = chain_tau(cal_seqs, slu, settings.max_joint_var_m2, stride=5, scorer_id=basis_id(args.basis))
    tau = thr.tau
    seqs, total, used, n_seq = chain.streams("S5", 0, args.frames_per_seq)
    t_stream = time.perf_counter() - t_start

    res: dict[str, object] = {}
    for n_req in (3, 10, 50):
        res[f"nreq_{n_req}"] = run_nreq(n_req, seqs, predictor, slu, tau, settings, timing=n_req == 3)
    shipped = run_nreq(3, seqs, predictor, slu, slu.tau.tau, settings, timing=False)
    lat = np.asarray(res["nreq_3"].pop("latency_ms"))  # type: ignore[union-attr]
    pred_lat = np.asarray(res["nreq_3"].pop("latency_predicting_ms"))  # type: ignore[union-attr]
    res["motion_service_latency_ms"] = {"p50": float(np.percentile(pred_lat, 50)),
                                        "p99": float(np.percentile(pred_lat, 99)), "max": float(pred_lat.max()),
                                        "ticks": int(pred_lat.size), "scope": "ticks with a full buffer (f_mot + SLU ran)",
                                        "all_ticks_p50": float(np.percentile(lat, 50)),
                                        "all_ticks_p99": float(np.percentile(lat, 99)),
                                        "what": "in-process per-tick path: decode pose3d -> Algorithm 1 (f_mot + "
                                                "SLU_mot) -> ISO occupancy + prediction encode; one thread"}
    res["setup"] = {
        "test": f"S5 deployment protocol, phase 0, first {args.frames_per_seq or 'all'} frames of each of "
                f"{n_seq} sequences: {used} of {total} phase-0 frames",
        "pose2d": "SIMULATED detector (seeded OOD events, ood_rate 0.05) + stereo triangulation, sim_rig(cam0, cam1)",
        "noise": args.noise, "detector_alpha": p2.alpha, "detector_frame_log_sigma": p2.frame_log_sigma,
        "detector_offset_std_m": [p2.offset_std_m, p2.offset_frame_std_m],
        "algorithm1_line10": "strict (paper: NaN M[0] appended)" if args.strict else
                             f"DEVIATION hold_last_pose (NaN M[0] -> last finite pose of H, cov {settings.hold_cov_m2} m^2 I, v=0)",
        "tau_mot": tau, "tau_mot_calibration": thr.calibration, "tau_mot_cal_windows_exceedance": thr.empirical_exceedance,
        "tau_shipped": slu.tau.tau, "tau_shipped_calibration": slu.tau.calibration,
        "nreq_3_with_shipped_tau": {k: shipped[k] for k in ("h_invalid_pct", "motion_valid_pct", "mpjpe_mm",
                                                           "slu_mot_ood_pct")},
        "s11_calibration_frames": cal_used, "eps_ood": EPS_OOD, "model": str(args.model),
        "seconds": round(time.perf_counter() - t_start, 1), "pose_stream_seconds": round(t_stream, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"bench-pipeline (Table III) on {res['setup']['test']}")  # type: ignore[index]
    print(f"2D stage: SIMULATED detector, noise={args.noise} (alpha {p2.alpha:.3f}, frame log-sigma "
          f"{p2.frame_log_sigma}, unreported offsets {p2.offset_std_m}/{p2.offset_frame_std_m} m); Algorithm 1 line 10: "
          f"{res['setup']['algorithm1_line10']}")  # type: ignore[index]
    print(f"{'N_req':>5s} | {'H invalid %':>11s} {'motion valid %':>14s} {'MPJPE mm':>9s} | paper: "
          f"{'H inv':>6s} {'valid':>6s} {'MPJPE':>6s} | SLU OOD %  pose OOD %")
    for n_req in (3, 10, 50):
        r = res[f"nreq_{n_req}"]
        pp = PAPER[n_req]
        print(f"{n_req:5d} | {r['h_invalid_pct']:11.2f} {r['motion_valid_pct']:14.2f} {r['mpjpe_mm']:9.2f} | "  # type: ignore[index]
              f"       {pp[0]:6.2f} {pp[1]:6.2f} {pp[2]:6.2f} | {r['slu_mot_ood_pct']:9.2f}  {r['pose_invalid_pct']:9.2f}")  # type: ignore[index]
    print(f"tau_mot {tau:.4g} calibrated on {thr.calibration}; with the shipped tau {slu.tau.tau:.4g} "
          f"({slu.tau.calibration}) N_req=3 gives motion valid {shipped['motion_valid_pct']:.2f} %, "
          f"SLU OOD {shipped['slu_mot_ood_pct']:.2f} %")
    lm = res["motion_service_latency_ms"]
    print(f"motion service latency pose3d-in -> occupancy-out: p50 {lm['p50']:.2f} ms, p99 {lm['p99']:.2f} ms "  # type: ignore[index]
          f"(targets 10 / 25 ms; {lm['ticks']} ticks)")  # type: ignore[index]
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
