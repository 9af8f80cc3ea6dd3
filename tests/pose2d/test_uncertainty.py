"""Uncertainty artefact: estimated on a simulated calibration set, saved, loaded, used by the service;
held-out 2D/3D chi-square coverage before/after (oracle: simulator truth)."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from services.pose2d.config import Pose2DSettings
from services.pose2d.cross_view import CrossViewModel
from services.pose2d.service import initial_uncertainty
from services.pose2d.uncertainty import (
    UncertaintyModel,
    coverage,
    estimate_uncertainty,
    fit_inflation,
    load_uncertainty,
    residual_rows,
    save_uncertainty,
)
from tools.pose2d_uncertainty import simulate_samples

LOG = logging.getLogger("test")


@pytest.fixture(scope="module")
def sets():
    s = Pose2DSettings(sigma_miscal=0.7)  # reported sigma 30 % too small, plus shared 3D offsets
    cal, calib = simulate_samples("two_person", list(range(10, 22)), 240, s, stride=8)
    held, _ = simulate_samples("two_person", list(range(50, 58)), 240, s, calib, stride=8)
    return s, calib, cal, held


def test_calibration_restores_coverage_on_held_out_data(sets):
    s, calib, cal, held = sets
    c1, c2 = calib.cameras
    rms = estimate_uncertainty(residual_rows(cal), "simulated")
    assert (rms.scale > 1 / 0.7 * 0.97).all()  # at least the miscalibration, per joint and channel
    # the cross-view block is far from zero: the shared 3D offsets move both views' pixels together
    # (its signs depend on the geometry: a 3D shift can move u in one view left and in the other right)
    assert np.linalg.norm(rms.r12, axis=(1, 2)).mean() > 0.3
    model = rms.inflated(fit_inflation(cal, c1, c2, rms, s.eps_m))
    raw = coverage(held, c1, c2, UncertaintyModel.identity("simulated"), cross=False, eps=s.eps_m)
    scaled = coverage(held, c1, c2, model, cross=False, eps=s.eps_m)
    full = coverage(held, c1, c2, model, cross=True, eps=s.eps_m)
    assert raw["coverage2d"] < 0.7 and raw["coverage3d"] < 0.7, raw
    assert scaled["coverage2d"] > 0.9, scaled
    assert abs(full["coverage3d"] - 0.95) <= 0.02, (raw, scaled, full)
    assert full["coverage3d"] > scaled["coverage3d"]  # the cross-view term is what closes the gap


def test_artefact_round_trip_and_service_loading(tmp_path, sets):
    _, _, cal, _ = sets
    model = estimate_uncertainty(residual_rows(cal), "simulated", description="test")
    path = tmp_path / "u.json"
    save_uncertainty(path, model, note="x")
    back = load_uncertainty(path)
    assert np.allclose(back.scale, model.scale) and np.allclose(back.corr, model.corr, atol=1e-9)
    assert back.detector_source == "simulated" and back.extra["note"] == "x"
    got = initial_uncertainty(Pose2DSettings(cross_view="artefact", uncertainty_path=str(path)), "simulated", LOG)
    assert np.allclose(got.scale, model.scale)
    with pytest.raises(ValueError, match="calibrated for detector 'simulated'"):
        initial_uncertainty(Pose2DSettings(cross_view="artefact", uncertainty_path=str(path)), "yolo", LOG)
    with pytest.raises(ValueError, match="does not exist"):
        load_uncertainty(tmp_path / "none.json")
    doc = json.loads(path.read_text())
    doc["scale"][3][1] = -1.0
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="scale factors must be finite and > 0"):
        load_uncertainty(path)
    doc["kind"] = "something.else"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="kind"):
        load_uncertainty(path)


def test_shipped_artefact_loads_and_says_simulated():
    m = load_uncertainty("models/pose2d_uncertainty_sim.json")
    assert m.detector_source == "simulated" and "SIMULATED" in m.description
    cov = m.extra["heldout_coverage_95"]
    assert abs(cov["calibrated"]["coverage3d"] - 0.95) <= 0.02 and cov["raw"]["coverage3d"] < 0.9


def test_online_calibration_starts_from_the_artefact_not_the_raw_sigma(tmp_path, sets, caplog):
    """Until calibrate_frames frames are in, valid poses use the artefact's scales when one exists for the
    backend; without one, the raw sigma with a warning."""
    _, _, cal, _ = sets
    model = estimate_uncertainty(residual_rows(cal), "simulated", description="test")
    path = tmp_path / "u.json"
    save_uncertainty(path, model)
    got = initial_uncertainty(Pose2DSettings(cross_view="calibrate", uncertainty_path=str(path)), "simulated", LOG)
    assert isinstance(got, UncertaintyModel) and np.allclose(got.scale, model.scale)
    with caplog.at_level("WARNING"):
        raw = initial_uncertainty(Pose2DSettings(cross_view="calibrate", uncertainty_path=str(tmp_path / "no.json")),
                                  "simulated", LOG)
    assert isinstance(raw, CrossViewModel) and "raw detector sigma" in caplog.text
    other = initial_uncertainty(Pose2DSettings(cross_view="calibrate", uncertainty_path=str(path)), "other", LOG)
    assert isinstance(other, CrossViewModel)  # an artefact of another detector is not used
