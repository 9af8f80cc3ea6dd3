"""Single-view guard (``make bench-single-view``): how close a person gets to the robot before the shield
hears of them, and what the guard costs in stops, with the guard off, on everywhere, and on in a zone.

Why: one camera cannot triangulate. A person who comes in where only one camera sees them is unknown to
the shield until the second camera sees them too, unless pose2d's single-view guard publishes them as OOD
``single_view`` (the shield stops for that). The guard's price is availability: it stops the robot for a
person one view sees far from the robot, where a triangulated person would let it run. ``single_view_zone``
limits it to rays that cross a box round the robot. This bench measures both sides on the simulated rig
of ``make run`` (CameraSettings defaults: the same cameras, image size and placement).

Offline and deterministic (simulated time, no Zenoh): a scripted person starts ``--start-m`` from the
robot base at each of ``--azimuths`` azimuths, stands, and walks straight to ``--stop-m`` from the base;
each 25 Hz tick goes through pose2d's own code (the SIMULATED detector with OOD events off, then
association, triangulation and tracking: services/pose2d/multi_person.py). What the shield is told is
what pose2d publishes: with one person in the cell, any published pose is that person.

Per approach and guard setting (``off``; ``everywhere``; ``zone``: the box of half-width ``--near-m``
round the base, 0-2.5 m high):
- ``first_known_m``: the person's distance from the base (pelvis, on the floor) at the first published pose;
- ``first_triangulated_m``: the same at the first valid (triangulated) pose;
- ``unknown_near_s``: time within ``--near-m`` of the base with a camera seeing them and nothing published
  (the shield decides without them: the safety gap);
- ``guard_stop_far_s``: time beyond ``--near-m`` with a ``single_view`` pose published (the robot is
  stopped for someone it need not stop for: the cost).
Summary per setting: medians and worst over the approaches. Also the floor map of which camera sees a
standing person where (tools/coverage.py), with where each approach's person was first published
(bench/results/single_view_coverage.png).

Run: ``python -m bench.bench_single_view`` (writes bench/results/single_view.json; about 30 s).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from services.camera.rig import PinholeCamera, calibration
from services.camera.simulation.scenario import HumanScript, Scenario, stand, walk
from services.camera.simulation.scripted import ScriptedMotion
from services.camera.simulation.truth import sim_truth
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.simulated_detector import SimulatedDetector
from shared.base_pose import WORLD_ORIGIN
from shared.metrics import Counters
from tools.coverage import HIPS, coverage_grid, plot, sim_cameras, views_seeing
from tools.coverage import summary as coverage_summary

RESULTS = Path(__file__).parent / "results"
PERIOD_S = 0.04  # 25 Hz, as the camera service
WALK_SPEED_MPS = 1.2
STAND_S = 1.0
ZONE_HEIGHT_M = 2.5
GUARDS = ("off", "everywhere", "zone")
COVER_EXTENT_M = 5.0


def pose2d_settings(guard: str, near_m: float) -> Pose2DSettings:
    zone = f"{-near_m} {-near_m} 0 {near_m} {near_m} {ZONE_HEIGHT_M}" if guard == "zone" else ""
    return Pose2DSettings(ood_rate=0.0, single_view_guard=guard != "off", single_view_zone=zone)


def approach(azimuth_deg: float, start_m: float, stop_m: float, seed: int) -> ScriptedMotion:
    script = HumanScript(start_distance=start_m, azimuth_deg=azimuth_deg,
                         phases=(stand(STAND_S), walk(stop_m, WALK_SPEED_MPS), stand(STAND_S)))
    sc = Scenario("single_view_approach", (script,), azimuth_jitter_deg=0.0, distance_jitter_m=0.0)
    return ScriptedMotion(sc, 0, seed)


def floor_distance(joints: np.ndarray) -> float:
    return float(np.linalg.norm(joints[HIPS, :2].mean(axis=0)))


def run_approach(motion: ScriptedMotion, cameras: list[PinholeCamera], settings: Pose2DSettings, duration_s: float,
                 near_m: float) -> dict[str, Any]:
    calib = calibration(cameras, stamp=0.0)
    est = MultiPersonEstimator(calib, settings, Counters(), logging.getLogger("bench.pose2d"))
    det = SimulatedDetector(settings, calib, logging.getLogger("bench.pose2d"))
    t0 = time.time() - 3600.0  # simulated time on the epoch scale the messages validate (an hour ago)
    first_known = first_tri = None
    unknown_near = stop_far = 0
    for k in range(int(round(duration_s / PERIOD_S))):
        t = k * PERIOD_S
        joints = motion.pose_at(t)
        truth = sim_truth("h0", "single_view_approach", joints, cameras, k, t0 + t)
        tick = StereoInput(t0 + t, k, tuple(c.cam for c in cameras), truths=(truth,))
        poses = est.estimate(tick, det.detect(tick), "simulated")
        d = floor_distance(joints)
        if poses and first_known is None:
            first_known = d
        if any(not p.ood for p in poses) and first_tri is None:
            first_tri = d
        if d <= near_m and not poses and views_seeing(joints[None], cameras)[0] > 0:
            unknown_near += 1
        if d > near_m and any(p.ood_reason == "single_view" for p in poses):
            stop_far += 1
    return {"first_known_m": None if first_known is None else round(first_known, 3),
            "first_triangulated_m": None if first_tri is None else round(first_tri, 3),
            "unknown_near_s": round(unknown_near * PERIOD_S, 3), "guard_stop_far_s": round(stop_far * PERIOD_S, 3)}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    known = [r["first_known_m"] for r in rows if r["first_known_m"] is not None]
    tri = [r["first_triangulated_m"] for r in rows if r["first_triangulated_m"] is not None]
    unk = [r["unknown_near_s"] for r in rows]
    far = [r["guard_stop_far_s"] for r in rows]
    return {
        "approaches": len(rows),
        "never_known": len(rows) - len(known),
        "first_known_m_median": round(statistics.median(known), 3) if known else None,
        "first_known_m_min": round(min(known), 3) if known else None,
        "first_triangulated_m_median": round(statistics.median(tri), 3) if tri else None,
        "approaches_unknown_near": sum(u > 0 for u in unk),
        "unknown_near_s_median": round(statistics.median(unk), 3),
        "unknown_near_s_max": round(max(unk), 3),
        "guard_stop_far_s_median": round(statistics.median(far), 3),
        "guard_stop_far_s_total": round(sum(far), 3),
    }


def first_known_points(azimuths: list[float], rows: list[dict[str, Any]]) -> np.ndarray:
    """Where (x, y, base frame) each approach's person was first published: [N, 2]."""
    pts = [r["first_known_m"] * np.array([math.cos(math.radians(az)), math.sin(math.radians(az))])
           for az, r in zip(azimuths, rows, strict=True) if r["first_known_m"] is not None]
    return np.array(pts).reshape(-1, 2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--azimuths", type=int, default=24, help="approach directions, evenly spaced round the base")
    ap.add_argument("--start-m", type=float, default=5.0, help="where each approach starts (m from the base)")
    ap.add_argument("--stop-m", type=float, default=0.6, help="where it ends (m from the base)")
    ap.add_argument("--near-m", type=float, default=2.0,
                    help="within this distance the shield must know the person (the guard zone's half-width)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS / "single_view.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("bench.pose2d").setLevel(logging.ERROR)  # per-track logs of hundreds of runs

    cameras = sim_cameras()
    azimuths = [360.0 * i / args.azimuths for i in range(args.azimuths)]
    duration = 2 * STAND_S + (args.start_m - args.stop_m) / WALK_SPEED_MPS
    rows: dict[str, list[dict[str, Any]]] = {g: [] for g in GUARDS}
    t_start = time.perf_counter()
    with tqdm(total=len(GUARDS) * len(azimuths), desc="approaches", unit="run") as bar:
        for guard in GUARDS:
            settings = pose2d_settings(guard, args.near_m)
            for az in azimuths:
                motion = approach(az, args.start_m, args.stop_m, args.seed)
                rows[guard].append({"azimuth_deg": az, **run_approach(motion, cameras, settings, duration,
                                                                     args.near_m)})
                bar.update()
    summary = {g: summarise(rows[g]) for g in GUARDS}

    grid, dist = coverage_grid(cameras, WORLD_ORIGIN, extent_m=COVER_EXTENT_M, step_m=0.1)
    # shares of the whole map: a disc through its corners holds every cell
    coverage = {**coverage_summary(grid, dist, radius_m=round(COVER_EXTENT_M * math.sqrt(2.0), 2)),
                "extent_m": COVER_EXTENT_M, "step_m": 0.1}
    png = args.out.with_name(args.out.stem + "_coverage.png")
    plot(grid, COVER_EXTENT_M, cameras, WORLD_ORIGIN, args.near_m, png,
         "Views seeing a standing person: grey none, orange one, green both", marks=[
             (first_known_points(azimuths, rows["off"]), "x", "r", "first known, guard off"),
             (first_known_points(azimuths, rows["zone"]), "o", "k", "first known, guard zone")])

    print(f"\nSingle-view guard, {len(azimuths)} approaches from {args.start_m} m to {args.stop_m} m at "
          f"{WALK_SPEED_MPS} m/s (simulated rig of make run; near = {args.near_m} m)")
    print(f"{'guard':<11} {'first known m (med/min)':>24} {'never':>6} {'unknown near: runs / max s':>27} "
          f"{'stops beyond near: med / total s':>33}")
    for g in GUARDS:
        s = summary[g]
        print(f"{g:<11} {s['first_known_m_median']!s:>11} / {s['first_known_m_min']!s:<10} {s['never_known']:>6} "
              f"{s['approaches_unknown_near']:>17} / {s['unknown_near_s_max']:<7} "
              f"{s['guard_stop_far_s_median']:>21} / {s['guard_stop_far_s_total']}")
    print(f"first triangulated (every setting): median {summary['off']['first_triangulated_m_median']} m")
    print(f"floor within ±{COVER_EXTENT_M} m seen by both cameras {coverage['both_pct']} %, one "
          f"{coverage['one_pct']} %, none {coverage['none_pct']} %; both views reach "
          f"{coverage['two_view_radius_m']} m from the base (map: {png})")

    result = {
        "setup": {"azimuths": len(azimuths), "start_m": args.start_m, "stop_m": args.stop_m, "near_m": args.near_m,
                  "walk_speed_mps": WALK_SPEED_MPS, "period_s": PERIOD_S, "seed": args.seed,
                  "zone": pose2d_settings("zone", args.near_m).single_view_zone,
                  "detector": "simulated (OOD events off)", "wall_s": round(time.perf_counter() - t_start, 1),
                  "platform": platform.platform()},
        **summary,
        "coverage": coverage,
        "per_approach": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
