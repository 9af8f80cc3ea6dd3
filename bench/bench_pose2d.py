"""pose2d benchmark: ``make bench-pose2d`` (``.venv-yolo/bin/python -m bench.bench_pose2d``).

1. CPU latency per frame of ultralytics' stock fused ``predict()`` and of our sigma path
   (services/pose2d/yolo_detector.py: letterbox, fused model keeping the sigma conv, NMS, mapping to
   13 joints with covariance), same weights, same image, interleaved in one run (the order rotates each
   frame; the overhead is also given as the median of the per-frame ratio, which shares each frame's
   load). Without ``--weights`` the weights are random (built from the bundled yolo26n-pose.yaml,
   offline): latency only.
2. 3D chi-square 95 % coverage on held-out SIMULATED noisy projections (scenario seeds not used for the
   artefact): raw detector sigma vs the shipped artefact models/pose2d_uncertainty_sim.json.
3. Tracking on the two_person scenario (simulated detector): id switches, ids created, matched frames.
4. A left/right swap in one view (services/pose2d/left_right.py): the simulated detector's detections with
   one person's left and right joints exchanged in one view for episodes of 5-15 frames (about a sixth
   of the frames), on the shipped rig and on a narrow one (25 deg apart); the defaults (``lr_check``, with the
   views-disagree check of section 5) beside the previous code's rules (``previous``: as detected unless
   only the mirrored labelling passes the gate, no views-disagree check), on the same detections in the
   same run. A published valid pose is ``valid_wrong`` when a joint is more than 0.2 m off
   and outside the 99.99 % ellipsoid of its own published covariance.
5. Views that disagree (stereo_pose.py, ``view_disagreement_chi2``): on a fifth of the frames 1-3 joints of
   one view are moved 10-80 px in a random direction with their sigma unchanged (an occluded joint a
   detector places with confidence); the check off and on, same detections.

Writes bench/results/pose2d.json (latency_ms.stock_p50, latency_ms.sigma_p50, coverage3d_95.raw,
coverage3d_95.calibrated, tracking.id_switches, lr_swap.<rig>.<rule>.swapped.valid_wrong_pct,
view_disagreement.<off|on>.displaced.valid_wrong_pct, ...). Sections 2 and 3 need no torch.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from services.camera.rig import calibration, sim_rig
from services.camera.simulation.scene import build_scene
from services.camera.simulation.truth import sim_truth
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.multi_person import MultiPersonEstimator
from services.pose2d.simulated_detector import SimulatedDetector
from services.pose2d.uncertainty import UncertaintyModel, coverage, load_uncertainty
from shared.joints import NUM_JOINTS
from shared.metrics import Counters
from tools.pose2d_uncertainty import simulate_samples

log = logging.getLogger("bench_pose2d")
REPO = Path(__file__).resolve().parents[1]
ARTEFACT = REPO / "models" / "pose2d_uncertainty_sim.json"
DT = 0.04
# a valid pose is wrong when a joint is this far off and outside its own 99.99 % ellipsoid (chi-square, 3 dof)
WRONG_M = 0.2
WRONG_MAHA2 = 21.1


def _bench_image(w: int = 640, h: int = 480) -> np.ndarray:
    """A fixed textured test image (the model's weights are random unless --weights: content is moot)."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 0.7) % 255, (y * 1.1) % 255, ((x + y) * 0.5) % 255], axis=-1) + rng.normal(0, 15, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def bench_latency(weights: str, frames: int, imgsz: int, nms_free: bool) -> dict[str, Any]:
    import torch
    from ultralytics import YOLO
    from ultralytics.nn.tasks import PoseModel

    from services.pose2d.yolo_detector import YoloPoseDetector

    tmp = None
    if not weights:  # random weights, saved as a checkpoint so both paths load the very same file
        torch.manual_seed(0)
        tmp = tempfile.NamedTemporaryFile(suffix=".pt", delete=False)
        m = PoseModel("yolo26n-pose.yaml", nc=1, verbose=False)
        # what a release checkpoint carries: stock predict reads the task and the class count from these
        m.names, m.task = {0: "person"}, "pose"
        torch.save({"model": m, "train_args": {"task": "pose"}}, tmp.name)
        weights = tmp.name
    img = _bench_image()
    stock = YOLO(weights, task="pose")
    ours = YoloPoseDetector(weights, device="cpu", imgsz=imgsz, nms_free=nms_free)
    # our own pipeline on the stock fused head (sigma deleted by Pose26.fuse): isolates sigma's cost
    from ultralytics.nn.tasks import load_checkpoint
    from ultralytics.utils.nms import non_max_suppression

    plain, _ = load_checkpoint(weights, device="cpu", fuse=False)
    plain.end2end = nms_free
    plain = plain.float().eval().fuse(verbose=False).to(memory_format=torch.channels_last)

    def plain_frame() -> int:
        x, _ = ours.preprocess(img)
        with torch.inference_mode():
            y = plain(x)
            y = y[0] if isinstance(y, (tuple, list)) else y
            return len(non_max_suppression(y, 0.25, 0.7, nc=1, max_det=20, end2end=nms_free)[0])

    kw = dict(imgsz=imgsz, device="cpu", verbose=False, conf=0.25, iou=0.7, max_det=20)
    if nms_free:
        kw["nms"] = False
    for _ in range(3):  # warm-up (first calls allocate, stock predict sets up its predictor)
        stock.predict(img, **kw)
        ours.detect_image("cam0", img)
        plain_frame()
    def stock_frame() -> int:
        return len(stock.predict(img, **kw)[0].boxes)

    def ours_frame() -> int:
        return len(ours.detect_image("cam0", img))

    paths = {"stock": stock_frame, "ours": ours_frame, "plain": plain_frame}
    times: dict[str, list[float]] = {k: [] for k in paths}
    counts: dict[str, int] = {}
    order = list(paths)
    for i in range(frames):  # interleaved, so load changes hit all alike; the order rotates so none always runs first
        for name in order[i % 3:] + order[:i % 3]:
            t0 = time.perf_counter()
            counts[name] = paths[name]()
            times[name].append(time.perf_counter() - t0)
    t_stock, t_ours, t_plain = (np.asarray(times[k]) for k in order)
    n_stock, n_ours = counts["stock"], counts["ours"]
    if tmp is not None:
        os.unlink(tmp.name)
    s50, o50, p50 = (float(np.median(t) * 1e3) for t in (t_stock, t_ours, t_plain))
    return {"stock_p50": s50, "sigma_p50": o50, "ours_without_sigma_p50": p50,
            "sigma_vs_without_pct": 100.0 * (o50 / p50 - 1.0), "stock_min": float(min(t_stock) * 1e3),
            "sigma_min": float(min(t_ours) * 1e3), "overhead_p50_pct": 100.0 * (o50 / s50 - 1.0),
            # the same frame's two timings share its load: the median of their ratio is the steadier figure
            "overhead_paired_median_pct": float(100.0 * (np.median(t_ours / t_stock) - 1.0)), "frames": frames,
            "imgsz": imgsz, "image": "640x480", "branch": "one-to-one (NMS-free)" if nms_free else "one-to-many + NMS",
            "weights": "random (yolo26n-pose.yaml)" if tmp is not None else weights,
            "detections_stock": n_stock, "detections_sigma": n_ours, "torch_threads": torch.get_num_threads()}


def bench_coverage(seeds: int) -> dict[str, Any]:
    model = load_uncertainty(ARTEFACT)
    s = Pose2DSettings()
    held, calib = simulate_samples("two_person", list(range(700, 700 + seeds)), 1000, s, stride=10)
    c1, c2 = calib.cameras
    raw = coverage(held, c1, c2, UncertaintyModel.identity("simulated"), cross=False, eps=s.eps_m)
    scaled = coverage(held, c1, c2, model, cross=False, eps=s.eps_m)
    cal = coverage(held, c1, c2, model, cross=True, eps=s.eps_m)
    return {"raw": raw["coverage3d"], "scaled_no_cross": scaled["coverage3d"], "calibrated": cal["coverage3d"],
            "coverage2d_95": {"raw": raw["coverage2d"], "calibrated": cal["coverage2d"]},
            "n_joints": cal["n_joints"], "heldout_seeds": [700, 700 + seeds - 1], "artefact": str(ARTEFACT.relative_to(REPO)),
            "data": "SIMULATED detector on simulator truth"}


def _ticks(scene: Any, scenario: str, cams: list, names: tuple[str, ...], frames: int) -> Iterator[tuple[tuple, StereoInput]]:
    """The scene's people's simulator truth and the stereo tick carrying it, ``frames`` ticks at 25 Hz ending now."""
    t0 = time.time() - frames * DT
    for k in range(frames):
        truths = tuple(sim_truth(h, scenario, j, cams, k, t0 + k * DT) for h, j in scene.poses_at(k * DT).items())
        yield truths, StereoInput(truths[0].stamp, k, names, truths=truths)


def bench_tracking(frames: int, seed: int) -> dict[str, Any]:
    """Two-person scenario through the simulated detector and the multi-person estimator; a valid pose
    counts for the true person nearest to it (mean joint error < 0.3 m)."""
    cams = sim_rig(["cam0", "cam1"])
    calib = calibration(cams)
    scene = build_scene("two_person", seed)
    s = Pose2DSettings(seed=seed)
    est = MultiPersonEstimator(calib, s, Counters())
    det = SimulatedDetector(s, calib)
    last: dict[str, str] = {}
    switches, matched, ood, published = 0, 0, 0, 0
    ids: set[str] = set()
    times = []
    for truths, tick in _ticks(scene, "two_person", cams, est.cams, frames):
        dets = det.detect(tick)
        t1 = time.perf_counter()
        poses = est.estimate(tick, dets, "simulated")
        times.append(time.perf_counter() - t1)
        for p in poses:
            published += 1
            ids.add(p.human)
            if p.ood or p.joints is None:
                ood += 1
                continue
            errs = {t.human: float(np.linalg.norm(p.joints - t.joints, axis=1).mean()) for t in truths}
            h = min(errs, key=errs.get)
            if errs[h] < 0.3:
                matched += 1
                switches += int(h in last and last[h] != p.human)
                last[h] = p.human
    return {"id_switches": switches, "ids_created": len(ids), "people": len(scene.humans), "frames": frames,
            "matched_valid_poses": matched, "ood_poses": ood, "published_poses": published,
            "estimate_ms_p50": float(np.median(times) * 1e3), "scenario": "two_person", "seed": seed}


def _outcomes(poses: list, truths: tuple, corrupted: set[str], out: dict[str, dict[str, int]], kind: str) -> None:
    """Counts each published pose as valid_right / valid_wrong / ood (module docstring), for the true
    person nearest its centroid, under ``kind`` if that person's detection was corrupted in a view this tick,
    else under ``clean``."""
    for p in poses:
        if p.joints is None:
            continue
        c = np.median(p.joints, axis=0)
        t = min(truths, key=lambda t: float(np.linalg.norm(np.median(t.joints, axis=0) - c)))
        row = out[kind if t.human in corrupted else "clean"]
        e = p.joints - t.joints
        maha2 = np.einsum("ji,jik,jk->j", e, np.linalg.inv(p.covs), e)
        wrong = bool(((np.linalg.norm(e, axis=1) > WRONG_M) & (maha2 > WRONG_MAHA2)).any())
        row["ood" if p.ood else "valid_wrong" if wrong else "valid_right"] += 1


def _rates(counts: dict[str, dict[str, int]]) -> dict[str, Any]:
    """Per kind of pose: each outcome's share (%) and the number of poses."""
    out: dict[str, Any] = {}
    for kind, c in counts.items():
        n = sum(c.values())
        out[kind] = {f"{k}_pct": 100.0 * v / max(n, 1) for k, v in c.items()} | {"poses": n}
    return out


def bench_lr_swap(frames: int, seeds: list[int]) -> dict[str, Any]:
    """Section 4 of the module docstring."""
    from services.pose2d.association import mirrored

    rigs = {"shipped_70deg": {}, "narrow_25deg": {"separation_deg": 25.0}}
    result: dict[str, Any] = {}
    for rig_name, rig_kw in rigs.items():
        cams = sim_rig(["cam0", "cam1"], **rig_kw)
        calib = calibration(cams)
        rules: dict[str, Any] = {}
        for rule in ("previous", "lr_check"):
            counts = {k: {"valid_right": 0, "valid_wrong": 0, "ood": 0} for k in ("swapped", "clean")}
            counters = Counters()
            for scenario in ("approach_reach", "two_person"):
                for seed in seeds:
                    s = Pose2DSettings(seed=seed, ood_rate=0.0) if rule == "lr_check" else Pose2DSettings(
                        seed=seed, ood_rate=0.0, lr_check=False, view_disagreement_chi2=0.0)
                    est = MultiPersonEstimator(calib, s, counters)
                    det = SimulatedDetector(s, calib)
                    scene = build_scene(scenario, seed)
                    rng = np.random.default_rng(seed)
                    episode: dict[str, tuple[str, int]] = {}  # human -> (camera, frames left)
                    for truths, tick in _ticks(scene, scenario, cams, est.cams, frames):
                        dets = det.detect(tick)
                        swapped: set[str] = set()
                        for t in truths:
                            cam, left = episode.get(t.human, ("", 0))
                            if left == 0 and rng.random() < 0.02:  # mean episode 10 frames: ~1/6 of frames
                                cam, left = str(rng.choice(est.cams)), int(rng.integers(5, 16))
                            episode[t.human] = (cam, max(left - 1, 0))
                            if left > 0:  # exchange left and right in this person's detection in that view
                                ci = t.cams.index(cam)
                                near = [float(np.abs(d.keypoints - t.joints2d[ci]).mean()) for d in dets[cam]]
                                i = int(np.argmin(near))
                                dets[cam][i] = mirrored(dets[cam][i])
                                swapped.add(t.human)
                        _outcomes(est.estimate(tick, dets, "simulated"), truths, swapped, counts, "swapped")
            rows = _rates(counts)
            rows["decided_by"] = {k.split("association.lr_", 1)[1]: v for k, v in counters.snapshot().items()
                                  if k.startswith("association.lr_") and k not in
                                  ("association.lr_swap_suspected", "association.lr_ambiguous")}
            rules[rule] = rows
        result[rig_name] = rules
    result["setup"] = {"scenarios": ["approach_reach", "two_person"], "seeds": seeds, "frames": frames,
                       "episode_frames": [5, 15], "valid_wrong": f"published valid, a joint > {WRONG_M} m off and Mahalanobis^2 > {WRONG_MAHA2}",
                       "data": "SIMULATED detector on simulator truth, swaps injected by the bench"}
    return result


def bench_view_disagreement(frames: int, seeds: list[int]) -> dict[str, Any]:
    """Section 5 of the module docstring."""
    from dataclasses import replace

    cams = sim_rig(["cam0", "cam1"])
    calib = calibration(cams)
    result: dict[str, Any] = {}
    for rule, chi2_max in (("off", 0.0), ("on", Pose2DSettings().view_disagreement_chi2)):
        counts = {k: {"valid_right": 0, "valid_wrong": 0, "ood": 0} for k in ("displaced", "clean")}
        for seed in seeds:
            s = Pose2DSettings(seed=seed, ood_rate=0.0, view_disagreement_chi2=chi2_max)
            est, det, scene = MultiPersonEstimator(calib, s, Counters()), SimulatedDetector(s, calib), build_scene(
                "approach_reach", seed)
            rng = np.random.default_rng(100 + seed)
            for truths, tick in _ticks(scene, "approach_reach", cams, est.cams, frames):
                dets = det.detect(tick)
                moved: set[str] = set()
                if rng.random() < 0.2:  # 1-3 joints of one view placed 10-80 px off, the sigma unchanged
                    cam = str(rng.choice(est.cams))
                    d = dets[cam][0]
                    uv = d.keypoints.copy()
                    j = rng.choice(NUM_JOINTS, int(rng.integers(1, 4)), replace=False)
                    ang = rng.uniform(0, 2 * np.pi, len(j))
                    uv[j] += rng.uniform(10, 80, len(j))[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
                    dets[cam][0] = replace(d, keypoints=uv)
                    moved.add(truths[0].human)
                _outcomes(est.estimate(tick, dets, "simulated"), truths, moved, counts, "displaced")
        result[rule] = _rates(counts) | {"view_disagreement_chi2": chi2_max}
    result["setup"] = {"scenario": "approach_reach", "seeds": seeds, "frames": frames, "displaced_share": 0.2,
                       "displacement_px": [10, 80], "joints": [1, 3], "rig": "shipped (70 deg)",
                       "data": "SIMULATED detector on simulator truth, displacements injected by the bench"}
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="", help="YOLO26-pose checkpoint (default: random weights, offline)")
    ap.add_argument("--frames", type=int, default=100, help="timed frames per path")
    ap.add_argument("--imgsz", type=int, default=640)
    ap.add_argument("--nms-free", action="store_true", help="time the one-to-one branch")
    ap.add_argument("--coverage-seeds", type=int, default=20)
    ap.add_argument("--tracking-frames", type=int, default=750)
    ap.add_argument("--lr-frames", type=int, default=500, help="frames per scenario and seed (left/right swaps)")
    ap.add_argument("--lr-seeds", type=int, default=3)
    ap.add_argument("--skip-latency", action="store_true", help="no torch/ultralytics: coverage and tracking only")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "pose2d.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    for noisy in ("services.pose2d.simulated_detector", "pose2d_uncertainty", "services.pose2d.multi_person"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    out: dict[str, Any] = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                       "load_avg_1m": os.getloadavg()[0]}}
    if not args.skip_latency:
        out["latency_ms"] = bench_latency(args.weights, args.frames, args.imgsz, args.nms_free)
        lat = out["latency_ms"]
        log.info("latency per frame (CPU, %s, %s): stock predict p50 %.1f ms, ours with sigma p50 %.1f ms "
                 "(%+.1f %%; paired per-frame median %+.1f %%, %d frames); min %.1f / %.1f ms; our pipeline on "
                 "the stock fused head (no sigma) p50 %.1f ms (sigma costs %+.1f %%)",
                 lat["branch"], lat["weights"], lat["stock_p50"], lat["sigma_p50"], lat["overhead_p50_pct"],
                 lat["overhead_paired_median_pct"], lat["frames"], lat["stock_min"], lat["sigma_min"],
                 lat["ours_without_sigma_p50"], lat["sigma_vs_without_pct"])
    out["coverage3d_95"] = bench_coverage(args.coverage_seeds)
    c = out["coverage3d_95"]
    log.info("3D chi2 95 %% coverage on held-out simulated projections: raw %.3f, scaled %.3f, calibrated %.3f "
             "(2D raw %.3f -> %.3f)", c["raw"], c["scaled_no_cross"], c["calibrated"], c["coverage2d_95"]["raw"],
             c["coverage2d_95"]["calibrated"])
    out["lr_swap"] = bench_lr_swap(args.lr_frames, list(range(args.lr_seeds)))
    for rig_name in ("shipped_70deg", "narrow_25deg"):
        for rule in ("previous", "lr_check"):
            r = out["lr_swap"][rig_name][rule]
            log.info("left/right swap in one view, %s rig, %-8s: swapped poses valid-wrong %5.1f %% / valid-right %5.1f %% "
                     "/ OOD %5.1f %% (%d); clean poses valid-wrong %.2f %% / OOD %.2f %% (%d); decided by %s", rig_name,
                     rule, r["swapped"]["valid_wrong_pct"], r["swapped"]["valid_right_pct"], r["swapped"]["ood_pct"],
                     r["swapped"]["poses"], r["clean"]["valid_wrong_pct"], r["clean"]["ood_pct"], r["clean"]["poses"],
                     r["decided_by"])
    out["view_disagreement"] = bench_view_disagreement(args.lr_frames, list(range(args.lr_seeds)))
    for rule in ("off", "on"):
        r = out["view_disagreement"][rule]
        log.info("joints displaced 10-80 px in one view, views_disagree check %-3s: displaced poses valid-wrong %5.1f %% "
                 "/ valid-right %5.1f %% / OOD %5.1f %% (%d); clean poses OOD %.2f %% (%d)", rule,
                 r["displaced"]["valid_wrong_pct"], r["displaced"]["valid_right_pct"], r["displaced"]["ood_pct"],
                 r["displaced"]["poses"], r["clean"]["ood_pct"], r["clean"]["poses"])
    out["tracking"] = bench_tracking(args.tracking_frames, 1)
    t = out["tracking"]
    log.info("tracking two_person (%d frames): id switches %d, ids %d for %d people, matched valid poses %d, "
             "estimate p50 %.2f ms", t["frames"], t["id_switches"], t["ids_created"], t["people"],
             t["matched_valid_poses"], t["estimate_ms_p50"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    log.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
