"""bench/bench_single_view.py on make run's rig: the guard closes the gap it measures, and the bench runs."""
from __future__ import annotations

import json

from bench import bench_single_view as bench
from tools.coverage import sim_cameras

BEHIND_ROBOT_DEG = 180.0  # from -x: the two-view area starts about 1 m from the base there (coverage map)


def approach_behind(guard: str) -> dict:
    motion = bench.approach(BEHIND_ROBOT_DEG, start_m=3.0, stop_m=0.6, seed=0)
    return bench.run_approach(motion, sim_cameras(), bench.pose2d_settings(guard, 2.0), duration_s=3.5, near_m=2.0)


def test_without_the_guard_a_person_one_camera_sees_comes_within_near_unknown():
    off, on = approach_behind("off"), approach_behind("everywhere")
    assert off["unknown_near_s"] >= 0.4 and off["first_known_m"] < 1.3
    assert on["unknown_near_s"] == 0.0 and on["first_known_m"] > 2.5
    assert on["first_triangulated_m"] == off["first_triangulated_m"]  # the guard adds a stop, not a position
    assert off["guard_stop_far_s"] == 0.0 and on["guard_stop_far_s"] > 0.0


def test_the_bench_writes_its_summary(tmp_path):
    out = tmp_path / "single_view.json"
    assert bench.main(["--azimuths", "2", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(bench.GUARDS) <= set(res) and all(res[g]["approaches"] == 2 for g in bench.GUARDS)
    cov = res["coverage"]
    assert 0 < cov["both_pct"] < 100 and abs(cov["both_pct"] + cov["one_pct"] + cov["none_pct"] - 100) < 0.2
    assert (tmp_path / "single_view_coverage.png").stat().st_size > 0
