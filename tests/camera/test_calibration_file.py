"""Stereo calibration file: round trip, the stereoCalibrate layout, clear errors."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from services.camera.calibration_file import CalibrationFileError, load_calibration, save_calibration
from services.camera.rig import sim_rig


@pytest.mark.parametrize("ext", ["yaml", "json"])
def test_round_trip(tmp_path: Path, ext: str) -> None:
    cams = sim_rig(["left", "right"], distortion=True)
    p = tmp_path / f"stereo.{ext}"
    save_calibration(p, cams)
    back = load_calibration(p)
    assert [c.cam for c in back] == ["left", "right"]
    for a, b in zip(cams, back):
        assert (a.width, a.height) == (b.width, b.height)
        for f in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=1e-12)


def test_stereo_pair_layout_gives_the_same_world_cameras(tmp_path: Path) -> None:
    """K1 D1 K2 D2 R T as cv2.stereoCalibrate returns them (x2 = R x1 + T) plus camera 1's pose."""
    c1, c2 = sim_rig(["a", "b"], distortion=True)
    R = c2.R @ c1.R.T
    T = c2.t - R @ c1.t
    p = tmp_path / "pair.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    for k, v in dict(K1=c1.K, D1=c1.dist[None], K2=c2.K, D2=c2.dist[None], R=R, T=T[:, None],
                     R1=c1.R, T1=c1.t[:, None]).items():
        fs.write(k, v)
    fs.write("width", 640)
    fs.write("height", 480)
    fs.release()
    a, b = load_calibration(p)
    assert (a.cam, b.cam) == ("cam0", "cam1")
    X = np.random.default_rng(1).uniform(-1, 2, (50, 3))
    np.testing.assert_allclose(b.project(X)[0], c2.project(X)[0], atol=1e-8)
    np.testing.assert_allclose(a.project(X)[0], c1.project(X)[0], atol=1e-8)


def test_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match="does not exist"):
        load_calibration(tmp_path / "missing.yaml")
    with pytest.raises(CalibrationFileError, match=r"\.yaml, \.yml or \.json"):
        save_calibration(tmp_path / "x.txt", sim_rig(["a"]))
    cams = sim_rig(["a", "b"])
    p = tmp_path / "bad.yaml"
    save_calibration(p, cams)
    text = p.read_text().replace("   R: !!opencv-matrix", "   Rx: !!opencv-matrix", 1)
    p.write_text(text)
    with pytest.raises(CalibrationFileError, match="'R' missing"):
        load_calibration(p)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("cameras_x", 1)
    fs.release()
    with pytest.raises(CalibrationFileError, match="neither"):
        load_calibration(p)
    # A non-rotation R is refused by the wire model's validation, naming the camera.
    bad = [cams[0].__class__(c.cam, c.width, c.height, c.K, c.dist, 2.0 * c.R, c.t) for c in cams]
    save_calibration(p, bad)
    with pytest.raises(CalibrationFileError, match="rotation"):
        load_calibration(p)
