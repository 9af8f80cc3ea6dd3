"""tools/coverage.py: which cameras see a standing person where, for the simulated rig or a calibration file."""
from __future__ import annotations

import json

import numpy as np

from services.camera.calibration_file import save_calibration
from services.camera.rig import look_at
from shared.base_pose import WORLD_ORIGIN, parse_base_pose
from tools.coverage import coverage_grid, main, sim_cameras, standing_person, summary, views_seeing


def test_standing_person_stands_over_the_origin():
    p = standing_person()
    assert np.allclose(p[[7, 8], :2].mean(axis=0), 0.0) and p[:, 2].min() >= 0.0 and 1.5 < p[:, 2].max() < 1.9


def test_a_person_in_front_of_both_cameras_is_seen_by_both_and_one_behind_them_by_none():
    cams = sim_cameras()
    near = standing_person() + np.array([1.3, 0.0, 0.0])  # the rig's look-at point
    behind = standing_person() + np.array([0.5, -6.0, 0.0])  # beyond the cameras, on the -y side
    assert list(views_seeing(np.stack([near, behind]), cams)) == [2, 0]


def test_the_map_moves_with_the_robot_base():
    base = parse_base_pose("1 0.5 0 0 0 1.57")
    g0, d0 = coverage_grid(sim_cameras(), WORLD_ORIGIN, 4.0, 0.2)
    g1, d1 = coverage_grid(sim_cameras(base), base, 4.0, 0.2)
    assert np.array_equal(d0, d1)
    assert (g0 != g1).mean() < 0.005  # the same map up to cells whose joints sit on an image border
    assert (g0 == 2).any() and (g0 == 1).any() and (g0 == 0).any()


def test_summary_reads_the_radii_off_the_grid():
    dist = np.array([[0.5, 1.0, 1.5, 2.5]])
    grid = np.array([[2, 2, 1, 0]])
    s = summary(grid, dist, radius_m=2.0)
    assert s["two_view_radius_m"] == 1.5 and s["any_view_radius_m"] == 2.5
    assert (s["both_pct"], s["one_pct"], s["none_pct"]) == (66.7, 33.3, 0.0)


def test_cli_on_a_calibration_file_matches_the_rig_it_was_written_from(tmp_path, capsys):
    calib = tmp_path / "stereo.yaml"
    save_calibration(calib, sim_cameras())
    assert main(["--calibration", str(calib), "--step", "0.2", "--out", str(tmp_path / "f.png")]) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert main(["--step", "0.2", "--out", str(tmp_path / "s.png")]) == 0
    from_sim = json.loads(capsys.readouterr().out)
    assert from_file.pop("source") == str(calib) and from_sim.pop("source").startswith("SIMULATED")
    assert from_file == from_sim and 0.5 < from_sim["two_view_radius_m"] < 2.0
    assert (tmp_path / "f.png").stat().st_size > 0


def test_cli_refuses_a_missing_file(tmp_path):
    assert main(["--calibration", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "x.png")]) == 2


def test_with_one_camera_turned_away_no_floor_is_seen_by_both():
    cams = sim_cameras()
    away = look_at(cams[1].cam, cams[1].position, cams[1].position + np.array([0.0, -5.0, -1.0]), 470.0,
                   cams[1].width, cams[1].height)
    g, _ = coverage_grid([cams[0], away], WORLD_ORIGIN, 3.0, 0.25)
    assert not (g == 2).any() and (g == 1).any()
