"""Table I of the paper, re-measured: ``make bench-motion`` (``python -m bench.bench_motion``).

Evaluates the shipped checkpoints in models/ only (no training) on both test protocols of
services/motion/evaluation/protocols.py, beside zero- and constant-velocity baselines computed in
the same run, and prints the published rows (quoted, marked). Writes bench/results/motion.json:
literature/deployment -> method -> mean11/mean13 (mm at 80/160/320/400 ms) + per-action rows,
calibration (NLL, χ²₃ coverage at 1/2/3 σ) of the final models, latency_ms p50/p99
(batch 1, one thread, frozen TorchScript through LearnedPredictor.predict).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.motion.evaluation.baselines import constant_velocity, zero_velocity
from services.motion.evaluation.evaluate import (
    ActionResult, evaluate_deployment, evaluate_literature, model_predictor, summarize,
)
from services.motion.evaluation.metrics import HORIZON_MS, at_horizons, chi2_3_coverage
from services.motion.evaluation.protocols import deployment_test_windows, literature_test_windows
from services.motion.learned_predictor import LearnedPredictor, load_model

log = logging.getLogger("bench_motion")
REPO = Path(__file__).resolve().parents[1]
MODELS = {
    "literature": {"stage1": "motion_literature_j22_stage1.pt", "final": "motion_literature_j22.pt"},
    "deployment": {"stage1": "motion_deployment_j13_stage1.pt", "final": "motion_deployment_j13.pt"},
}
# Quoted, not measured. Literature rows: siMLPe paper (Guo et al. 2023) / the paper's Table I,
# root-removed 32-joint protocol, 15 actions. "Ours" rows: the paper, 13 joints, world coordinates,
# all S5 windows (its own protocol; not comparable with the literature rows).
QUOTED = {
    "zero_velocity (siMLPe paper)": [23.8, 44.4, 76.1, 88.2],
    "One FC (siMLPe paper)": [14.0, 33.2, 68.0, 81.5],
    "HisRep (Mao et al. 2020)": [10.4, 22.6, 47.1, 58.3],
    "siMLPe (Guo et al. 2023)": [9.6, 21.7, 46.3, 57.3],
    "paper: Ours (stage 1)": [8.7, 16.7, 41.1, 54.5],
    "paper: Ours (final)": [18.4, 28.1, 53.1, 67.2],
}
PROTOCOL_TEXT = {
    "literature": "root removed, 22 joints predicted, MPJPE over the 32-joint assembly (mm), "
                  "S5, 256 windows/action, RandomState(1234567890) alternating draws, 25 fps",
    "deployment": "world coordinates (global motion restored, z up), 13 wire joints incl. hips, "
                  "MPJPE (mm), S5, every window stride 1, both 50->25 fps phases",
}


def _baseline(kind: str):  # type: ignore[no-untyped-def]
    fn = zero_velocity if kind == "zero_velocity" else constant_velocity

    def run(obs: np.ndarray) -> tuple[np.ndarray, None]:
        return fn(obs, 10), None

    return run


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _method_entry(results: dict[str, ActionResult]) -> dict[str, Any]:
    s = summarize(results)
    entry: dict[str, Any] = {
        "mean11": at_horizons(s["mean11"]),
        "mean13": at_horizons(s["mean13"]),
        "per_frame_mean11": [float(v) for v in s["mean11"]],
        "per_action": {a: {"status": r.status, "windows": r.windows, "mpjpe": at_horizons(r.mpjpe_mm)}
                       for a, r in results.items()},
    }
    with_sig = [r for r in results.values() if r.nll is not None]
    if with_sig:
        maha = np.concatenate([r.maha_sq for r in with_sig if r.maha_sq is not None])
        nll = np.mean([r.nll for r in with_sig if r.status == "exact"], 0)
        entry["calibration"] = {
            "nll_nats_m_mean11": at_horizons(nll),
            "nll_nats_m_mean11_all_frames": float(nll.mean()),
            "coverage_chi2_3": chi2_3_coverage(maha),
        }
    return entry


def latency(model_path: Path, n: int = 1000) -> dict[str, float]:
    """Batch-1 predict() wall time (ms) on one thread, after 100 warm-up calls."""
    torch.set_num_threads(1)
    pred = LearnedPredictor(load_model(model_path))
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(50, 13, 3)) * 0.05 + [1.0, 0.5, 1.0]
    for _ in range(100):
        pred.predict(poses, None)
    times, cpu = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.thread_time()
        pred.predict(poses, None)
        times.append((time.perf_counter() - t0) * 1000.0)
        cpu.append((time.thread_time() - c0) * 1000.0)
    # Wall time is what the service sees; thread CPU time is the inference cost without the
    # waits for a core that a shared machine adds (the p99 gap between the two is contention).
    return {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99)),
            "mean": float(np.mean(times)), "cpu_p50": float(np.percentile(cpu, 50)),
            "cpu_p99": float(np.percentile(cpu, 99)), "calls": n, "threads": 1,
            "runtime": "torchscript (frozen)"}


def _row(name: str, vals: list[float], extra: str = "") -> str:
    return f"  {name:<34}" + "".join(f"{v:9.1f}" for v in vals) + (f"   {extra}" if extra else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models-dir", type=Path, default=REPO / "models")
    parser.add_argument("--data-dir", default=None, help="H3.6M folder (else $HRC_H36M_DIR)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "motion.json")
    parser.add_argument("--latency-calls", type=int, default=1000)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(int(os.environ.get("HRC_TORCH_THREADS", "1")))
    t_start = time.monotonic()
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=REPO, check=False).stdout.strip()
    except OSError:
        commit = "unknown"
    out: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "commit": commit, "loadavg_start": list(os.getloadavg())},
        "horizons_ms": list(HORIZON_MS),
        "units": "MPJPE mm; NLL nats per 3-D point with metres",
        "notes": "mean11 = 11 S5 actions with both subactions (exact); mean13 = 13 available "
                 "(directions, sittingdown: subaction 2 only, approx); discussion, waiting missing",
        "models": {},
        "quoted": {k: {"mpjpe": v, "quoted": True,
                       "protocol": "paper's own (13 joints, world)" if k.startswith("paper") else
                       "literature, 15 actions"} for k, v in QUOTED.items()},
    }
    loaders = {"literature": (literature_test_windows, evaluate_literature),
               "deployment": (deployment_test_windows, evaluate_deployment)}
    for proto, (load_windows, evaluate) in loaders.items():
        windows = load_windows(args.data_dir)
        out[proto] = {"protocol": PROTOCOL_TEXT[proto]}
        methods: dict[str, Any] = {"zero_velocity": _baseline("zero_velocity"),
                                   "constant_velocity": _baseline("constant_velocity")}
        for method, fname in MODELS[proto].items():
            path = args.models_dir / fname
            if not path.is_file():
                log.warning("missing %s: %s row skipped", path, method)
                continue
            methods[method] = model_predictor(load_model(path))
            out["models"][f"{proto}.{method}"] = {"file": fname, "sha256": _sha256(path)}
        for method, fn in methods.items():
            t0 = time.monotonic()
            out[proto][method] = _method_entry(evaluate(fn, windows))
            log.info("%s %s: %.1f s", proto, method, time.monotonic() - t0)
    final = args.models_dir / MODELS["deployment"]["final"]
    if final.is_file():
        out["latency_ms"] = latency(final, args.latency_calls)
        out["latency_ms"]["loadavg_1min"] = os.getloadavg()[0]  # shared machine: context for p99
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    report(out)
    log.info("wrote %s in %.0f s", args.out, time.monotonic() - t_start)


def report(out: dict[str, Any]) -> None:
    """Print Table I side by side (stdout is the product of a bench script)."""
    lines = [f"Motion prediction, H3.6M S5 (machine: {out['machine']['platform']}, "
             f"{out['machine']['cpus']} CPUs, torch {out['machine']['torch']}, commit {out['machine']['commit']})",
             f"MPJPE [mm] at {'/'.join(map(str, out['horizons_ms']))} ms. {out['notes']}."]
    header = "  " + " " * 34 + "".join(f"{h:>7}ms" for h in out["horizons_ms"])
    for proto in ("literature", "deployment"):
        lines += ["", f"== {proto} protocol: {out[proto]['protocol']}", header]
        for method in ("zero_velocity", "constant_velocity", "stage1", "final"):
            if method in out[proto]:
                lines.append(_row(f"{method} (11 exact)", out[proto][method]["mean11"]))
                lines.append(_row(f"{method} (13 available)", out[proto][method]["mean13"]))
        lines.append("  quoted (not measured here):")
        for name, q in out["quoted"].items():
            lines.append(_row(name, q["mpjpe"], f"[quoted; {q['protocol']}]"))
        lines.append("  per action (zero_velocity | stage1 | final at 80/400 ms):")
        zv = out[proto]["zero_velocity"]["per_action"]
        for action, r in zv.items():
            cells = [f"{r['mpjpe'][0]:6.1f}/{r['mpjpe'][3]:6.1f}"]
            for m in ("stage1", "final"):
                if m in out[proto]:
                    pa = out[proto][m]["per_action"][action]["mpjpe"]
                    cells.append(f"{pa[0]:6.1f}/{pa[3]:6.1f}")
            lines.append(f"    {action:<16} {r['status']:<7} n={r['windows']:<6} " + " | ".join(cells))
        cal = out[proto].get("final", {}).get("calibration")
        if cal:
            cov = cal["coverage_chi2_3"]
            lines.append("  final, raw Gaussians: NLL " + "/".join(f"{v:.2f}" for v in cal["nll_nats_m_mean11"])
                         + " nats (m); coverage " + ", ".join(
                             f"{k} {v['empirical'] * 100:.1f}% (nominal {v['nominal'] * 100:.1f}%)"
                             for k, v in cov.items()))
    if "latency_ms" in out:
        lat = out["latency_ms"]
        lines.append(f"\nLatency batch 1, 1 thread, {lat['runtime']}: p50 {lat['p50']:.2f} ms, "
                     f"p99 {lat['p99']:.2f} ms wall; thread CPU p50 {lat['cpu_p50']:.2f} / p99 "
                     f"{lat['cpu_p99']:.2f} ms ({lat['calls']} calls; load average "
                     f"{lat['loadavg_1min']:.1f} on {out['machine']['cpus']} CPUs)")
    print("\n".join(lines))  # noqa: T201 - a benchmark's table is its output


if __name__ == "__main__":
    main()
