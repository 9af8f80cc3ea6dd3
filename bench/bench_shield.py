"""Shield scenarios (issue 7): the simulated person vs the simulated Panda doing pick-and-place.

Offline and deterministic (simulated time, no Zenoh): the camera service's scripted scene gives the
true pose at any time (services/camera/simulation); a simulated camera samples it at 25 Hz; each
sample reaches the shield ``LATENCY_S`` later as an Occupancy built by the motion service's own code
(services/motion: ISO 13855 sets, or the constant-velocity predictor with the conformal calibration
artefact in models/); the shield runs its real cycle (services/shield/decision.py, failsafe.py) at
10 ms; the simulated robot executes the verified plans. The same run with both set types:

- ``conformal``: predicted steps with conformal radii, step 0 the current measurement; the learned
  deployment model (models/motion_deployment_j13.pt, 50 observed frames) with its max-score
  calibration when both files exist, else the constant-velocity predictor with its max-score
  calibration (``setup.set_types`` says which ran); OOD frames fall back to ISO sets (fallback flag)
  and break the input window, as motion does; each ball capped at the ISO 13855 ball where that is
  smaller, as the motion service does by default (its ``iso_cap``);
- ``conformal_uncapped``: the same model and calibration with ``iso_cap`` off (the conformal balls alone);
- ``conformal_cv``: constant-velocity predictor with the paper's per-cell calibration (extra row);
- ``iso``: ISO 13855 balls r_meas + v_max t around the last valid measured pose;
- ``unshielded`` (control, no cycle timings): the shield off, full speed every cycle, so the contact
  metric is shown to fire when nothing stops the robot (also in the seed sweeps).

Scenarios (shared-table work: the person works at a table edge 1.1 m from the robot base, outside
the Panda's reach but inside the protective distance of 2.0 m/s ISO sets, and steps in to reach into
the robot's path): walk_1.6 (walk to the table at 1.6 m/s, work there), reach_2.0 (at the table, step
in to 0.7 m and reach at 2.0 m/s, twice), ood_burst (table_approach_reach with 1 s of OOD frames from
just before the step-in), camera_dropout (the same with 0.6 s without frames), sprint_2.5 (camera
scenario table_sprint_2p5: run at 2.5 m/s to the table, then lunge at 2.5 m/s to 0.6 m into the
robot's path while the shield assumes v_max = 2.0 m/s: contacts at speed are possible there and
reported). reach_2.0 and sprint_2.5 are also swept over seeds 0..5 (``<scenario>_seeds``).

Per scenario and set type: ``contacts_at_speed`` (episodes where a ground-truth body-part capsule,
radius = half the part thickness of shared/body.py, touches a robot link capsule, secure radius not
included, while any joint moves), ``time_full_speed_s`` (path speed >= 0.99 of nominal),
``cycles_completed`` (pick-and-place loops). Top level: shield cycle ``cycle_ms.p50/p99`` (wall
clock of one decision over all runs; this 2-core machine is shared, so CPU time is reported too).

Run: ``python -m bench.bench_shield`` (writes bench/results/shield.json; a few minutes).
"""
from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from services.camera.simulation.scene import build_scene
from services.motion.config import MotionSettings
from services.motion.constant_velocity import ConstantVelocityPredictor
from services.motion.iso13855 import Iso13855Sets
from services.motion.occupancy_builder import ArtefactRadii, occupancy_message, predicted_sets
from services.shield import panda
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.decision import decide_verified
from services.shield.inputs import StreamState
from services.shield.robot import SimulatedRobot
from shared import keys
from shared.body import PART_EXTRA, part_segments
from shared.capsules import pairwise_capsule_clearance
from shared.inbox import Received
from shared.joints import NUM_JOINTS

log = logging.getLogger("bench.shield")
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "shield.json"
# Set types. "conformal": the learned deployment model (models/motion_deployment_j13.pt, predict on
# 50 observed frames) with its joint session-level max-score calibration at eps 0.01 (bench_conformal),
# when both files are there; otherwise (recorded in setup.predictors) the constant-velocity predictor
# with its max-score calibration. "conformal_cv": the constant-velocity predictor with the paper's
# per-cell calibrator at eps 0.01, as an extra row. "iso": ISO 13855 balls.
LEARNED_MODEL = ROOT / "models" / "motion_deployment_j13.pt"
LEARNED_CAL = ROOT / "models" / "calibration_motion_deployment_j13_maxscore_session_eps0.01.json"
CV_MAXSCORE_CAL = ROOT / "models" / "calibration_constant_velocity_maxscore_eps0.01.json"
CV_PAPER_CAL = ROOT / "models" / "calibration_constant_velocity_paper_eps0.01.json"
SET_TYPES: dict[str, str] = {"conformal": "learned_or_cv", "conformal_uncapped": "learned_or_cv_uncapped",
                             "iso": "iso", "conformal_cv": "cv_paper"}
UNCAPPED = "_uncapped"  # kind suffix: the same set model with predicted_sets(..., iso_cap=False)
SERVICE_ISO_CAP = bool(MotionSettings.model_fields["iso_cap"].default)  # what the motion service publishes
# Control row: the same robot with the shield off (full-speed plan every cycle, people ignored). It
# shows that the contact metric fires when nothing stops the robot (the check is not vacuous).
CONTROL = "unshielded"
SWEEP_SEEDS = 6  # these scenarios are also run over seeds 0..5 (start azimuth / distance, stature, timing jitter)
SWEEP = ("reach_2.0", "sprint_2.5")  # -> results "<scenario>_seeds"
CAM_DT = 0.04  # 25 Hz camera
K_PRED = 10
LATENCY_S = 0.08  # capture -> occupancy at the shield (frame, inference, transport; shield.md §2.5)
MEAS_SIGMA_M = 0.005  # step-0 uncertainty (notes: >= 5 mm); poses are the simulator's truth
V_MAX = 2.0  # shield and set growth speed (m/s)
CONTACT_SUBSTEP_S = 0.002
MOVING_RAD_S = 1e-4
FULL_SPEED = 0.99


@dataclass(frozen=True)
class ScenarioSpec:
    scene: str  # camera scenario name (services/camera/simulation/scenario.py)
    duration_s: float
    ood: tuple[float, float] | None = None  # OOD frames in [t0, t1)
    dropout: tuple[float, float] | None = None  # no frames in [t0, t1)


# Shared-table work cycles (services/camera/simulation/scenario.py, TABLE_EDGE_M = 1.1 m from the
# base): close collaboration is where the set type matters; far from the robot both give full speed.
SCENARIOS: dict[str, ScenarioSpec] = {
    "walk_1.6": ScenarioSpec("table_walk_1p6", 20.0),
    "reach_2.0": ScenarioSpec("table_reach_2p0", 20.0),
    # OOD frames / no frames from just before the step-in until the reach (seed 0: step-in at ~9.0 s)
    "ood_burst": ScenarioSpec("table_approach_reach", 20.0, ood=(8.8, 9.8)),
    "camera_dropout": ScenarioSpec("table_approach_reach", 20.0, dropout=(9.0, 9.6)),
    # run at 2.5 m/s to the table, wait, lunge at 2.5 m/s into the robot's path, against 2.0 m/s sets
    "sprint_2.5": ScenarioSpec("table_sprint_2p5", 20.0),
}


@dataclass
class SetModel:
    """How one set type is built: predictor (None = ISO only), its window length, calibration."""

    name: str
    predictor: object | None
    k_in: int
    calibration: Path | None
    model_path: Path | None = None
    iso_cap: bool = SERVICE_ISO_CAP  # predicted_sets(..., iso_cap=...) (motion setting iso_cap)


def set_model(kind: str, cache: dict) -> SetModel:
    if kind in cache:
        return cache[kind]
    if kind.endswith(UNCAPPED):
        m = replace(set_model(kind[:-len(UNCAPPED)], cache), iso_cap=False)
    elif kind == "iso":
        m = SetModel("iso13855", None, 1, None)
    elif kind == CONTROL:
        m = SetModel(CONTROL, None, 1, None)
    elif kind == "learned_or_cv" and LEARNED_MODEL.is_file() and LEARNED_CAL.is_file():
        from services.motion.learned_predictor import load_predictor
        pred = load_predictor(LEARNED_MODEL)
        m = SetModel(pred.name, pred, pred.k_in, LEARNED_CAL, LEARNED_MODEL)
    elif kind == "learned_or_cv":
        log.warning("learned model or its calibration missing (%s, %s): conformal row uses the constant-velocity "
                    "predictor with %s", LEARNED_MODEL.name, LEARNED_CAL.name, CV_MAXSCORE_CAL.name)
        m = SetModel("constant_velocity(window=2)", ConstantVelocityPredictor(k_in=2, k_pred=K_PRED, dt=CAM_DT), 2, CV_MAXSCORE_CAL)
    else:
        m = SetModel("constant_velocity(window=2)", ConstantVelocityPredictor(k_in=2, k_pred=K_PRED, dt=CAM_DT), 2, CV_PAPER_CAL)
    cache[kind] = m
    return m


class OccupancySource:
    """Simulated camera + motion service for one person: Occupancy per frame, both set types."""

    def __init__(self, model: SetModel, t0_epoch: float) -> None:
        self.model = model
        self.t0 = t0_epoch
        self.iso = Iso13855Sets(V_MAX, K_PRED, CAM_DT)
        self.radii = (ArtefactRadii(str(model.calibration), str(model.model_path) if model.model_path else None)
                      if model.calibration is not None else None)
        self.anchor = None
        self.hist: list[np.ndarray] = []
        self.seq = 0
        self.covs = np.tile(np.eye(3) * MEAS_SIGMA_M**2, (NUM_JOINTS, 1, 1))

    def frame(self, t_capture: float, pose: np.ndarray | None):
        """Occupancy for a frame captured at ``t_capture`` (pose None = OOD frame)."""
        stamp = self.t0 + t_capture
        ood = pose is None
        k_in = self.model.k_in
        if not ood:
            self.anchor = self.iso.anchor(pose, self.covs, stamp)
            self.hist = (self.hist + [pose])[-k_in:]
        else:
            self.hist = []  # Algorithm 1: an OOD frame breaks the window
        iso_sets = self.iso.sets(stamp, self.anchor, NUM_JOINTS)
        self.seq += 1
        if self.model.predictor is None or ood or len(self.hist) < k_in:
            return occupancy_message("h0", self.seq, stamp, iso_sets, mode="iso13855", v_max=V_MAX,
                                     model_id="iso13855", fallback=ood, ood=ood)
        # ground-truth inputs with the model's nominal input covariance (as calibrated)
        means, covs = self.model.predictor.predict(np.stack(self.hist), None)
        built = predicted_sets(iso_sets, means, covs, self.radii, iso_cap=self.model.iso_cap)
        return occupancy_message("h0", self.seq, stamp, built.sets, mode="conformal", v_max=V_MAX,
                                 model_id=self.model.name, epsilon=self.radii.epsilon,
                                 calibration_id=self.radii.calibration_id, fallback=built.fallback)


def truth_clearance(pose: np.ndarray, q: np.ndarray) -> float:
    """Ground truth: body-part capsules (half thickness) vs physical link capsules."""
    ha, hb = part_segments(pose)
    ra, rb, rr = panda.link_capsules(q[None])
    return float(pairwise_capsule_clearance(ra[0], rb[0], rr - panda.SECURE_RADIUS, ha, hb, PART_EXTRA).min())


def run_episode(name: str, spec: ScenarioSpec, model: SetModel, seed: int, cfg: ShieldSettings) -> tuple[dict, list, list]:
    sets = model.name + ("" if model.iso_cap else " (uncapped)")
    motion = build_scene(spec.scene, seed).humans[0].motion
    cell = build_cell(cfg)
    robot = SimulatedRobot(cell.path)
    t0_epoch = time.time() - spec.duration_s - 60.0  # sane, past capture stamps
    src = OccupancySource(model, t0_epoch)
    pending: list[tuple[float, object]] = []
    latest: Received | None = None
    next_capture = 0.0
    key = keys.occupancy("h0")
    dt = cfg.cycle_s
    n = int(round(spec.duration_s / dt))
    wall, cpu = [], []
    contacts, in_contact, full_speed_s, min_clear = 0, False, 0.0, np.inf
    s_start = robot.path_state().s
    states: dict[str, int] = {}
    for i in range(n):
        t = i * dt
        # camera frames captured up to now, arriving LATENCY_S later
        while next_capture <= t + 1e-9:
            tc = next_capture
            next_capture += CAM_DT
            if spec.dropout and spec.dropout[0] <= tc < spec.dropout[1]:
                continue
            ood = bool(spec.ood and spec.ood[0] <= tc < spec.ood[1])
            pending.append((tc + LATENCY_S, src.frame(tc, None if ood else motion.pose_at(tc))))
        while pending and pending[0][0] <= t + 1e-9:
            arrival, occ = pending.pop(0)
            latest = Received(key, occ, t0_epoch + arrival, arrival)
        streams = [StreamState(key, "h0", latest, None)] if latest is not None else []
        state = robot.path_state()
        w0, c0 = time.perf_counter(), time.thread_time()
        if model.name == CONTROL:
            robot.execute(cell.failsafe.candidate(state, 1.0))
            states["CONTINUE"] = states.get("CONTINUE", 0) + 1
        else:
            verdict, res = decide_verified(streams, t0_epoch + t, t, True, cell.failsafe, state, cfg)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.thread_time() - c0)
            states[verdict.state] = states.get(verdict.state, 0) + 1
            if res is not None and res.plan is not None:
                robot.execute(res.plan)
        # execute one cycle, checking ground-truth contact at 2 ms
        for k in range(int(round(dt / CONTACT_SUBSTEP_S))):
            tau = (k + 1) * CONTACT_SUBSTEP_S
            q, dq = robot.plan.joints(np.array([robot.t + tau]))
            c = truth_clearance(motion.pose_at(t + tau), q[0])
            min_clear = min(min_clear, c)
            hit = c < 0.0 and np.abs(dq[0]).max() > MOVING_RAD_S
            if hit and not in_contact:
                contacts += 1
                log.warning("%s/%s: contact at speed t=%.3f s, |qd|max %.3f rad/s", name, sets, t + tau, np.abs(dq[0]).max())
            in_contact = hit
        if state.sd >= FULL_SPEED:
            full_speed_s += dt
        robot.step(dt)
    s_end = robot.path_state().s
    out = {
        "contacts_at_speed": contacts,
        "time_full_speed_s": round(full_speed_s, 3),
        "cycles_completed": int((s_end - s_start) // cell.path.period),
        "path_progress_cycles": round((s_end - s_start) / cell.path.period, 3),
        "min_truth_clearance_m": round(float(min_clear), 4),
        "states": states,
        "duration_s": spec.duration_s,
    }
    return out, wall, cpu


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip() or "none"
    except OSError:
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    global LEARNED_CAL
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="comma-separated scenario names")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--calibration", default=None,
                    help=f"conformal set artefact of the learned model (default {LEARNED_CAL.name})")
    ap.add_argument("--sweep-seeds", type=int, default=SWEEP_SEEDS,
                    help=f"seeds of the extra sweep over {', '.join(SWEEP)} (<= 1: none)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.calibration:
        LEARNED_CAL = Path(args.calibration).resolve()
    cfg = ShieldSettings(v_human=V_MAX)
    names = [s for s in args.only.split(",") if s] or list(SCENARIOS)
    results: dict = {}
    wall_all, cpu_all = [], []
    models: dict = {}
    for name in names:
        results[name] = {}
        for sets, kind in SET_TYPES.items():
            r, wall, cpu = run_episode(name, SCENARIOS[name], set_model(kind, models), args.seed, cfg)
            results[name][sets] = r
            wall_all += wall
            cpu_all += cpu
            log.info("%-15s %-17s contacts %d  full speed %.2f s  cycles %d (%.2f)  min clearance %.3f m  %s",
                     name, sets, r["contacts_at_speed"], r["time_full_speed_s"], r["cycles_completed"],
                     r["path_progress_cycles"], r["min_truth_clearance_m"], r["states"])
        results[name][CONTROL] = run_episode(name, SCENARIOS[name], set_model(CONTROL, models), args.seed, cfg)[0]
        log.info("%-15s %-17s contacts %d  (shield off)", name, CONTROL, results[name][CONTROL]["contacts_at_speed"])
    for name in (n for n in SWEEP if n in names and args.sweep_seeds > 1):
        sweep: dict = {}
        for sets, kind in {**SET_TYPES, CONTROL: CONTROL}.items():
            rows = [run_episode(name, SCENARIOS[name], set_model(kind, models), sd, cfg)[0]
                    for sd in range(args.sweep_seeds)]
            sweep[sets] = {"contacts_at_speed": [r["contacts_at_speed"] for r in rows],
                           "time_full_speed_s": [r["time_full_speed_s"] for r in rows],
                           "min_truth_clearance_m": [r["min_truth_clearance_m"] for r in rows]}
            log.info("%s seeds 0..%d %-17s contacts %s  full speed %s s  min clearance %s", name, args.sweep_seeds - 1,
                     sets, sweep[sets]["contacts_at_speed"], sweep[sets]["time_full_speed_s"],
                     sweep[sets]["min_truth_clearance_m"])
        results[f"{name}_seeds"] = sweep
        for sets, row in sweep.items():  # beside the seed-0 row, so a reader of <scenario>.<sets> sees them
            results[name][sets]["contacts_at_speed_seeds_0_%d" % (args.sweep_seeds - 1)] = row["contacts_at_speed"]
    w, c = np.array(wall_all) * 1e3, np.array(cpu_all) * 1e3
    results["cycle_ms"] = {"p50": round(float(np.percentile(w, 50)), 3), "p99": round(float(np.percentile(w, 99)), 3),
                           "cpu_p50": round(float(np.percentile(c, 50)), 3), "cpu_p99": round(float(np.percentile(c, 99)), 3),
                           "n": int(w.size)}
    ratio = {}
    for name in names:
        iso_t = results[name]["iso"]["time_full_speed_s"]
        ratio[name] = round(results[name]["conformal"]["time_full_speed_s"] / iso_t, 3) if iso_t > 0 else None
    tot_c = sum(results[n]["conformal"]["time_full_speed_s"] for n in names)
    tot_i = sum(results[n]["iso"]["time_full_speed_s"] for n in names)
    ratio["all"] = round(tot_c / tot_i, 3) if tot_i > 0 else None  # summed over the scenarios run
    results["full_speed_ratio_conformal_over_iso"] = ratio  # None: ISO never reached full speed
    ratio_cap = {}
    for name in names:
        iso_t = results[name]["iso"]["time_full_speed_s"]
        ratio_cap[name] = round(results[name]["conformal_uncapped"]["time_full_speed_s"] / iso_t, 3) if iso_t > 0 else None
    tot_cap = sum(results[n]["conformal_uncapped"]["time_full_speed_s"] for n in names)
    ratio_cap["all"] = round(tot_cap / tot_i, 3) if tot_i > 0 else None
    results["full_speed_ratio_conformal_uncapped_over_iso"] = ratio_cap
    results["setup"] = {
        "v_max_mps": V_MAX, "latency_s": LATENCY_S, "camera_hz": 1 / CAM_DT, "cycle_s": cfg.cycle_s,
        "interval_s": cfg.interval_s,
        "set_types": {k: {"predictor": set_model(v, models).name,
                          "calibration": (c.name if (c := set_model(v, models).calibration) else None),
                          "iso_cap": set_model(v, models).iso_cap}
                      for k, v in SET_TYPES.items()},
        "scenes": {k: v.scene for k, v in SCENARIOS.items()},
        "either_model": cfg.either_model,
        "seed": args.seed, "machine": platform.processor() or platform.machine(), "python": platform.python_version(),
        "commit": git_commit(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    log.info("cycle wall p50 %.3f ms p99 %.3f ms (cpu p50 %.3f p99 %.3f); full-speed ratio conformal/iso %s, "
             "conformal_uncapped/iso %s; wrote %s", results["cycle_ms"]["p50"], results["cycle_ms"]["p99"],
             results["cycle_ms"]["cpu_p50"], results["cycle_ms"]["cpu_p99"], ratio, ratio_cap, args.out)
    for name in names:  # the set types side by side
        log.info("%-15s %s", name, "  ".join(f"{k}: contacts {results[name][k]['contacts_at_speed']} full speed "
                                             f"{results[name][k]['time_full_speed_s']:.2f} s" for k in (*SET_TYPES, CONTROL)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
