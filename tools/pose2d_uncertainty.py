"""Make the pose2d uncertainty artefact from a SIMULATED calibration set, and report its coverage.

    python -m tools.pose2d_uncertainty [--out models/pose2d_uncertainty_sim.json] [--scenario two_person]

The calibration set is the simulated detector (services/pose2d/simulated_detector.py, default
settings unless flags say otherwise) run on the simulated scene's truth (services/camera/simulation)
seen by the simulator's default rig: several scenario seeds (each a new set of subjects with their own
3D joint-definition offsets), OOD-flagged frames left out. Held-out frames come from other seeds. The
artefact is therefore calibrated for the SIMULATED detector only (detector_source='simulated'); a real
detector needs its own calibration set (mocap or a calibrated multi-view rig) through the same
functions (services/pose2d/uncertainty.py).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from services.camera.rig import PinholeCamera, calibration, sim_rig
from services.camera.simulation.scene import build_scene
from services.camera.simulation.truth import sim_truth
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.uncertainty import (
    StereoSample,
    UncertaintyModel,
    coverage,
    estimate_uncertainty,
    fit_inflation,
    residual_rows,
    save_uncertainty,
)
from shared.messages import Calibration

log = logging.getLogger("pose2d_uncertainty")
DT = 0.04


def simulate_samples(scenario: str, seeds: list[int], frames: int, settings: Pose2DSettings,
                     calib: Calibration | None = None, stride: int = 1) -> tuple[list[StereoSample], Calibration]:
    """Per seed: the scenario's people over ``frames`` ticks (every ``stride``-th detected), detected by the
    simulated detector (its seed = the scenario seed); OOD-flagged views are left out."""
    cams = sim_rig(["cam0", "cam1"])
    calib = calib or calibration(cams, stamp=time.time())
    c1, c2 = calib.cameras[0].cam, calib.cameras[1].cam
    out: list[StereoSample] = []
    t0 = time.time() - 1e4
    for seed in seeds:
        scene = build_scene(scenario, seed)
        det = SimulatedDetector(settings.model_copy(update={"seed": seed}), calib, log)
        rig = [PinholeCamera.from_model(c) for c in calib.cameras]
        for k in range(0, frames, stride):
            stamp = t0 + k * DT
            for human, joints in scene.poses_at(k * DT).items():
                tr = sim_truth(human, scenario, joints, rig, k, stamp)
                dets = det.detect(StereoInput(stamp, k, (c1, c2), truth=tr))
                if not dets[c1] or not dets[c2] or dets[c1][0].ood or dets[c2][0].ood:
                    continue
                out.append(StereoSample(dets[c1][0], dets[c2][0], tr.joints, tr.joints2d[0], tr.joints2d[1],
                                        tr.in_view[0] & tr.in_view[1]))
    return out, calib


def evaluate(samples: list[StereoSample], calib: Calibration, model: UncertaintyModel, eps: float) -> dict[str, dict]:
    """Coverage at 95 % of: the raw sigma, the scaled sigma alone, the scaled sigma with the cross-view term."""
    c1, c2 = calib.cameras[0], calib.cameras[1]
    raw = UncertaintyModel.identity(model.detector_source)
    return {"raw": coverage(samples, c1, c2, raw, cross=False, eps=eps),
            "scaled": coverage(samples, c1, c2, model, cross=False, eps=eps),
            "calibrated": coverage(samples, c1, c2, model, cross=True, eps=eps)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="models/pose2d_uncertainty_sim.json")
    ap.add_argument("--scenario", default="two_person")
    ap.add_argument("--calib-seeds", type=int, default=40, help="scenario seeds of the calibration set")
    ap.add_argument("--heldout-seeds", type=int, default=20, help="other seeds, held out for the coverage report")
    ap.add_argument("--frames", type=int, default=1000, help="ticks per seed (25 Hz)")
    ap.add_argument("--stride", type=int, default=10, help="keep every n-th tick (neighbouring ticks are alike)")
    ap.add_argument("--pooled", action="store_true", help="one scale/correlation for all joints")
    ap.add_argument("--no-fit-coverage", dest="fit_coverage", action="store_false",
                    help="keep the RMS scale factors (no common factor fitted to 95 %% 3D coverage on the calibration set)")
    ap.add_argument("--sigma-miscal", type=float, default=1.0, help="simulated detector's sigma miscalibration")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = Pose2DSettings(sigma_miscal=args.sigma_miscal)
    calib_seeds = list(range(100, 100 + args.calib_seeds))
    held_seeds = list(range(900, 900 + args.heldout_seeds))
    t0 = time.perf_counter()
    cal, calib = simulate_samples(args.scenario, calib_seeds, args.frames, settings, stride=args.stride)
    held, _ = simulate_samples(args.scenario, held_seeds, args.frames, settings, calib, stride=args.stride)
    desc = (f"SIMULATED detector (alpha={settings.alpha}, sigma_miscal={settings.sigma_miscal}, "
            f"offset_std_m={settings.offset_std_m}, noise={settings.noise}) on scenario {args.scenario}, "
            f"seeds {calib_seeds[0]}-{calib_seeds[-1]}, {len(cal)} person-frames; not valid for a real detector")
    rms = estimate_uncertainty(residual_rows(cal), "simulated", per_joint=not args.pooled, description=desc)
    k = fit_inflation(cal, calib.cameras[0], calib.cameras[1], rms, settings.eps_m) if args.fit_coverage else 1.0
    model = rms.inflated(k)
    report = evaluate(held, calib, model, settings.eps_m)
    report["rms_scaled_calibrated"] = coverage(held, calib.cameras[0], calib.cameras[1], rms, True, settings.eps_m)
    save_uncertainty(args.out, model, heldout_coverage_95=report, eps_m=settings.eps_m, coverage_inflation=k,
                     heldout=dict(seeds=held_seeds, person_frames=len(held)),
                     per_joint=not args.pooled, generator="python -m tools.pose2d_uncertainty")
    log.info("calibration set %d, held-out %d person-frames (%.1f s)", len(cal), len(held), time.perf_counter() - t0)
    log.info("common inflation k=%.3f fitted on the calibration set", k)
    log.info("scale factors per joint (u1, v1, u2, v2): %s", model.summary())
    log.info("held-out coverage at 95 %%: %s", json.dumps(report))
    log.info("wrote %s", Path(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
