"""Latency, message sizes and CPU of the running pipeline (``make bench-latency``), and a soak mode
(``--soak 600``) that counts lost occupancy messages and memory growth.

Everything is measured from outside, by an executor probe (deploy/probe.py) subscribed on the same
router, with the capture stamp every message carries (same clock: one machine):
- capture -> frame / pose3d / occupancy: arrival at the probe - capture stamp of that message;
- capture -> command (end to end): for each capture stamp S that reached pose3d, the first shield
  command whose ``data_stamp`` >= S (the decision took that capture into account) - S;
- stage deltas: pose3d -> occupancy and occupancy -> command arrivals of the same stamp;
- CPU per service: utime+stime from /proc/<pid>/stat over the measuring window, % of one core;
- lost occupancy: gaps in each person's ``seq`` (motion numbers every occupancy it publishes);
- RSS growth: VmRSS at the end - after warm-up, per service (the reported figure is the worst).
Runs at the camera's 25 Hz for 1 person (scenario approach_reach) and for the most people a scripted
scenario has (the camera has no 4-person scenario; ``two_person`` is used and this is recorded)."""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import socket
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bench.bench_faults import exit_on_sigterm
from deploy.pipeline import SERVICES, Deployment

log = logging.getLogger("bench_latency")
RESULTS = Path(__file__).resolve().parent / "results" / "latency.json"
CASES = {1: "approach_reach", 2: "two_person"}  # people -> scripted scenario with that many people
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (s), from /proc/<pid>/stat (fields 14 and 15)."""
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / CLK_TCK


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def pct(values: list[float] | np.ndarray) -> dict[str, float | int | None]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50, method="inverted_cdf")),
            "p99": float(np.percentile(a, 99, method="inverted_cdf")), "max": float(a.max())}


def latencies(evs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Per-stage and end-to-end latencies (ms) from one window of probe events."""
    ms = 1e3
    frame = [ms * (e["t"] - e["stamp"]) for e in evs["frame"]]
    pose_t = {(e["human"], e["stamp"]): e["t"] for e in evs["pose"]}
    occ_t = {(e["human"], e["stamp"]): e["t"] for e in evs["occ"]}
    pose = [ms * (t - s) for (_, s), t in pose_t.items()]
    occ = [ms * (occ_t[k] - k[1]) for k in pose_t if k in occ_t]  # only occupancy of real captures
    pose_to_occ = [ms * (occ_t[k] - pose_t[k]) for k in pose_t if k in occ_t]
    cmds = sorted(evs["cmd"], key=lambda e: e["t"])
    c_t = np.array([c["t"] for c in cmds])
    c_ds = np.array([c["data_stamp"] for c in cmds])
    # running max of data_stamp: the first command at or after which stamp S is covered
    covered = np.maximum.accumulate(c_ds) if len(cmds) else c_ds
    e2e, occ_to_cmd = [], []
    for (h, s), t_occ in occ_t.items():
        if (h, s) not in pose_t:
            continue
        i = int(np.searchsorted(covered, s - 1e-9))  # covered is non-decreasing
        if i < len(cmds) and c_t[i] >= t_occ - 0.5:
            e2e.append(ms * (c_t[i] - s))
            occ_to_cmd.append(ms * (c_t[i] - t_occ))
    return {
        "capture_to_frame_ms": pct(frame), "capture_to_pose3d_ms": pct(pose), "capture_to_occupancy_ms": pct(occ),
        "pose3d_to_occupancy_ms": pct(pose_to_occ), "occupancy_to_command_ms": pct(occ_to_cmd),
        "end_to_end_ms": pct(e2e),
    }


def sizes(evs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    out = {}
    for k, name in (("frame", "frame"), ("pose", "pose3d"), ("occ", "occupancy"), ("cmd", "command")):
        s = [e["size"] for e in evs[k]]
        out[name] = {"mean_bytes": float(np.mean(s)) if s else None, "max_bytes": int(max(s)) if s else None,
                     "rate_hz": None}
    return out


def seq_losses(occ: list[dict[str, Any]]) -> dict[str, Any]:
    """Missing seq numbers per person (arrival order; a restart of motion resets seq: counted apart),
    with when each gap was seen (s after the first message) and how long it was."""
    by: dict[str, list[tuple[float, int]]] = defaultdict(list)
    for e in sorted(occ, key=lambda e: e["t"]):
        by[e["human"]].append((e["t"], e["seq"]))
    t_first = min((e["t"] for e in occ), default=0.0)
    lost, resets, dup, gaps = 0, 0, 0, []
    for human, seqs in by.items():
        for (_, a), (t, b) in zip(seqs, seqs[1:]):
            if b == a + 1:
                continue
            if b <= a:
                resets += b < a
                dup += b == a
            else:
                lost += b - a - 1
                gaps.append({"human": human, "t_s": round(t - t_first, 3), "missing": b - a - 1})
    return {"lost": lost, "resets": resets, "duplicates": dup, "received": len(occ), "gaps": gaps[:200]}


def window(dep: Deployment, t0: float, t1: float) -> dict[str, list[dict[str, Any]]]:
    return {k: [e for e in dep.select(k, t0) if e["t"] <= t1] for k in ("frame", "pose", "occ", "cmd")}


def usage(dep: Deployment) -> dict[str, tuple[float, float, float]]:
    """service -> (wall time, cpu seconds, rss MB) now."""
    now = time.monotonic()
    return {n: (now, cpu_seconds(dep.procs[n].pid), rss_mb(dep.procs[n].pid)) for n in ("router", *SERVICES)}


def start(log_dir: Path, scenario: str, streams: str, zenoh_config_file: str = "") -> Deployment:
    dep = Deployment(log_dir, port=_free_port(), service_args={"camera": ["--scenario", scenario]},
                     restart_delay_s=1.0, probe_streams=streams, zenoh_config_file=zenoh_config_file)
    dep.start()
    if not dep.wait_for(lambda: dep.select("occ"), 90.0, 0.2):
        dep.close()
        raise RuntimeError(f"no occupancy within 90 s; logs in {log_dir}")
    return dep


def run_case(people: int, duration: float, warmup: float, log_dir: Path, zcfg: str = "") -> dict[str, Any]:
    scenario = CASES[people]
    dep = start(log_dir / f"people{people}", scenario, "cmd,occ,pose,frame,alive", zcfg)
    try:
        time.sleep(warmup)
        t0, u0 = time.time(), usage(dep)
        time.sleep(duration)
        t1, u1 = time.time(), usage(dep)
        restarts = {n: p.restarts for n, p in dep.procs.items() if p.restarts}
    finally:
        dep.close()
    evs = window(dep, t0, t1)
    out: dict[str, Any] = {"people": people, "scenario": scenario, "window_s": t1 - t0, **latencies(evs)}
    sz = sizes(evs)
    for k, name in (("frame", "frame"), ("pose", "pose3d"), ("occ", "occupancy"), ("cmd", "command")):
        sz[name]["rate_hz"] = len(evs[k]) / (t1 - t0)
    out["message_sizes"] = sz
    out["cpu_percent_of_one_core"] = {n: 100.0 * (u1[n][1] - u0[n][1]) / (u1[n][0] - u0[n][0]) for n in u0}
    out["rss_mb"] = {n: u1[n][2] for n in u1}
    out["occupancy_seq"] = seq_losses(evs["occ"])
    out["restarts"] = restarts
    e = out["end_to_end_ms"]
    log.info("%d person(s): end-to-end capture->command p50 %.1f ms p99 %.1f ms (n=%d); cpu %s", people,
             e["p50"] or float("nan"), e["p99"] or float("nan"), e["n"],
             {k: round(v, 1) for k, v in out["cpu_percent_of_one_core"].items()})
    return out


def run_soak(duration: float, warmup: float, log_dir: Path, zcfg: str = "", sample_s: float = 10.0) -> dict[str, Any]:
    dep = start(log_dir / "soak", CASES[1], "cmd,occ,pose", zcfg)
    try:
        time.sleep(warmup)
        t0 = time.time()
        samples = [(0.0, {n: v[2] for n, v in usage(dep).items()})]
        while time.time() - t0 < duration:
            time.sleep(min(sample_s, max(duration - (time.time() - t0), 0.01)))
            samples.append((time.time() - t0, {n: v[2] for n, v in usage(dep).items()}))
        t1 = time.time()
        restarts = {n: p.restarts for n, p in dep.procs.items() if p.restarts}
    finally:
        dep.close()
    evs = window(dep, t0, t1)
    seq = seq_losses(evs["occ"])
    growth = {n: samples[-1][1][n] - samples[0][1][n] for n in samples[0][1]}
    ts = np.array([s[0] for s in samples])
    slope = {n: float(np.polyfit(ts, [s[1][n] for s in samples], 1)[0] * 600.0) if len(ts) > 2 else None
             for n in samples[0][1]}
    out = {
        "duration_s": t1 - t0, "warmup_s": warmup, "lost_occupancy": seq["lost"], "occupancy_seq": seq,
        "rss_growth_mb": max(growth.values()), "rss_growth_mb_per_service": growth,
        "rss_trend_mb_per_600s": slope, "rss_samples_mb": samples[::6] + [samples[-1]],
        "end_to_end_ms": latencies(evs)["end_to_end_ms"], "restarts": restarts,
    }
    log.info("soak %.0f s: lost occupancy %d of %d, RSS growth max %.2f MB %s", out["duration_s"], seq["lost"],
             seq["received"], out["rss_growth_mb"], {k: round(v, 2) for k, v in growth.items()})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_latency", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0, help="measuring window per case (s)")
    p.add_argument("--warmup", type=float, default=10.0, help="discarded start-up (pose2d calibrates first)")
    p.add_argument("--people", default="1,2", help="cases to run (people per scenario: 1, 2)")
    p.add_argument("--soak", type=float, default=0.0, help="also soak this long (s), e.g. 600")
    p.add_argument("--soak-only", action="store_true")
    p.add_argument("--zenoh-config-file", default="", help="JSON5 every process applies first (QoS experiments)")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--log-dir", type=Path, default=None)
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    exit_on_sigterm()
    log_dir = ns.log_dir or Path(tempfile.mkdtemp(prefix="bench_latency_"))
    # Keep the other section of an earlier run (latency and soak are often run separately).
    res: dict[str, Any] = json.loads(ns.out.read_text()) if ns.out.exists() else {}
    meta = {"machine": {"cpus": os.cpu_count(), "loadavg_start": os.getloadavg(), "platform": platform.platform()},
            "definitions": __doc__, "log_dir": str(log_dir), "camera_rate_hz": 25.0,
            "four_people": "not run: the camera's scripted scenarios have at most 2 people (two_person)"}
    meta["zenoh_config_file"] = ns.zenoh_config_file
    if not ns.soak_only:
        cases = {f"people_{n}": run_case(int(n), ns.duration, ns.warmup, log_dir, ns.zenoh_config_file) for n in ns.people.split(",") if n}
        res["cases"] = cases
        first = cases[next(iter(cases))]
        res["end_to_end_ms"] = {"p50": first["end_to_end_ms"]["p50"], "p99": first["end_to_end_ms"]["p99"],
                                "n": first["end_to_end_ms"]["n"], "people": first["people"]}
        res["_meta"] = meta
    if ns.soak > 0:
        res["soak"] = run_soak(ns.soak, ns.warmup, log_dir, ns.zenoh_config_file)
        res["soak"]["zenoh_config_file"] = ns.zenoh_config_file
        res.setdefault("_meta", meta)["soak_log_dir"] = str(log_dir)
    ns.out.parent.mkdir(parents=True, exist_ok=True)
    ns.out.write_text(json.dumps(res, indent=2) + "\n")
    e = res.get("end_to_end_ms", {})
    log.info("wrote %s; end-to-end capture->command p50 %s ms, p99 %s ms", ns.out, _f(e.get("p50")), _f(e.get("p99")))
    if "soak" in res:
        log.info("soak: lost_occupancy %s, rss_growth_mb %.2f", res["soak"]["lost_occupancy"], res["soak"]["rss_growth_mb"])
    return 0


def _f(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f}"


if __name__ == "__main__":
    raise SystemExit(main())
