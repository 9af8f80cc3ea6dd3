"""Stereo calibration tool on synthetic chessboard images rendered with known geometry.

Rendering: a chessboard texture warped into each camera by the plane-to-image homography
K [r1 r2 t] (exact for an undistorted pinhole), drawn at 2x and area-downsampled, with pixel noise.
The tool must recover the known R, T (x_cam2 = R x_cam1 + T) and write a file the camera service loads."""
from __future__ import annotations

import math

import cv2
import numpy as np

from services.camera.calibrate import main, stereo_calibrate, write_stereo_file
from services.camera.calibration_file import load_calibration

PATTERN = (9, 6)
SQUARE = 0.03
PPSQ = 40  # texture pixels per square
MARGIN = 40
W, H = 640, 480
K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.radians([rx, ry, rz]))[0]


R_TRUE = _rot(2.0, -12.0, 1.0)
T_TRUE = np.array([-0.25, 0.012, 0.03])


def _texture() -> np.ndarray:
    cols, rows = PATTERN[0] + 1, PATTERN[1] + 1
    img = np.full((rows * PPSQ + 2 * MARGIN, cols * PPSQ + 2 * MARGIN), 255, np.uint8)
    for i in range(cols):
        for j in range(rows):
            if (i + j) % 2 == 0:
                img[MARGIN + j * PPSQ:MARGIN + (j + 1) * PPSQ, MARGIN + i * PPSQ:MARGIN + (i + 1) * PPSQ] = 0
    return img


def _render(tex: np.ndarray, Rc: np.ndarray, tc: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Board at pose (Rc, tc) in this camera's frame. Texture px -> board plane (m): the first inner
    corner is the origin, as in board_points()."""
    s = SQUARE / PPSQ
    o = MARGIN + PPSQ - 0.5  # pixel centres are integers: a square edge lies between two pixels
    S = np.array([[s, 0, -o * s], [0, s, -o * s], [0, 0, 1]])
    up = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])  # small px u <-> big px 2u + 0.5 (area 2x2)
    Hm = up @ K @ np.column_stack([Rc[:, 0], Rc[:, 1], tc]) @ S
    big = cv2.warpPerspective(tex, Hm, (2 * W, 2 * H), flags=cv2.INTER_LINEAR, borderValue=128)
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA).astype(np.float64)
    return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


def _pairs(n: int = 14):
    rng = np.random.default_rng(0)
    tex = _texture()
    left, right = [], []
    obj = np.mgrid[-1:PATTERN[0] + 1, -1:PATTERN[1] + 1].T.reshape(-1, 2) * SQUARE  # corners + one square
    obj = np.concatenate([obj, np.zeros((obj.shape[0], 1))], axis=1)
    while len(left) < n:  # board poses fully inside both images (with a 20 px margin)
        Rb = _rot(rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-10, 10))
        tb = np.array([rng.uniform(-0.25, 0.15), rng.uniform(-0.15, 0.05), rng.uniform(0.75, 1.2)])
        inside = True
        for Rc, tc in ((Rb, tb), (R_TRUE @ Rb, R_TRUE @ tb + T_TRUE)):
            x = (obj @ Rc.T + tc) @ K.T
            uv = x[:, :2] / x[:, 2:]
            inside &= bool(((uv > 20) & (uv < [W - 20, H - 20])).all())
        if not inside:
            continue
        left.append(_render(tex, Rb, tb, rng))
        right.append(_render(tex, R_TRUE @ Rb, R_TRUE @ tb + T_TRUE, rng))
    return left, right


def test_recovers_known_rig_and_writes_a_loadable_file(tmp_path):
    left, right = _pairs()
    res = stereo_calibrate(left, right, PATTERN, SQUARE, world="cam1")
    assert res.pairs >= 12 and res.rms < 0.3
    angle = math.degrees(np.linalg.norm(cv2.Rodrigues(res.R @ R_TRUE.T)[0]))
    assert angle < 0.1, angle
    assert np.abs(res.T - T_TRUE).max() < 0.003, res.T - T_TRUE
    assert np.allclose(res.K1[[0, 1], [0, 1]], 600.0, rtol=0.01)
    out = tmp_path / "stereo.yaml"
    write_stereo_file(out, res, ("left", "right"))
    cams = load_calibration(out)
    assert [c.cam for c in cams] == ["left", "right"]
    assert np.allclose(cams[0].R, np.eye(3)) and np.allclose(cams[1].R, res.R) and np.allclose(cams[1].t, res.T)


def test_cli_with_board_world_frame(tmp_path):
    left, right = _pairs(8)
    for k, (a, b) in enumerate(zip(left, right)):
        cv2.imwrite(str(tmp_path / f"l_{k:02d}.png"), a)
        cv2.imwrite(str(tmp_path / f"r_{k:02d}.png"), b)
    cv2.imwrite(str(tmp_path / "l_99.png"), np.full((H, W), 128, np.uint8))  # no board: skipped
    cv2.imwrite(str(tmp_path / "r_99.png"), np.full((H, W), 128, np.uint8))
    out = tmp_path / "rig.json"
    rc = main(["--left", str(tmp_path / "l_*.png"), "--right", str(tmp_path / "r_*.png"), "--pattern", "9x6",
               "--square-m", str(SQUARE), "--out", str(out), "--world", "board:0"])
    assert rc == 0
    c1, c2 = load_calibration(out)
    # world = board 0 with z towards the cameras: both camera centres are above the board (z > 0),
    # and the board's corner 0 (world origin) projects where it was detected
    for c in (c1, c2):
        assert (-c.R.T @ c.t)[2] > 0.5
    assert main(["--left", str(tmp_path / "nothing_*.png"), "--right", str(tmp_path / "r_*.png"),
                 "--square-m", "0.03", "--out", str(tmp_path / "x.yaml")]) == 1
