"""Stereo calibration tool: chessboard image pairs -> the calibration file the camera service reads.

    python -m services.camera.calibrate --left 'calib/left_*.png' --right 'calib/right_*.png' \\
        --pattern 9x6 --square-m 0.025 --out config/stereo.yaml [--world board:0] [--cam-names cam0,cam1]

Per pair: ``cv2.findChessboardCorners`` + ``cv2.cornerSubPix`` in both views (pairs where either view
fails are skipped, and said so); each camera's intrinsics by ``cv2.calibrateCamera``; then
``cv2.stereoCalibrate`` with the intrinsics fixed gives R, T (x_cam2 = R x_cam1 + T). The file is the
stereo-pair layout of calibration_file.py (K1, D1, K2, D2, R, T, R1, T1, width, height, cam_names, plus
rms and the pair count). Camera 1's world extrinsics R1/T1: ``--world cam1`` (world = camera-1 frame:
its z is not up, which the motion model and the reachable sets assume; fix it with a hand-eye calibration)
or ``--world board:K`` (world = the board of pair K: origin at its first detected corner, x along the first
row, z towards the cameras, i.e. up for a board lying flat in the cell). The shield then takes the robot
base's pose in this world frame (``HRC_SHIELD_ROBOT_BASE``; identity when the board origin is the base).

Pairs whose per-view reprojection error after the mono calibration is far above the median
(mis-detected corners) are dropped and the cameras calibrated again. Chessboard corner order can
come back rotated by 180 deg; when the two views of a pair disagree, the
second view's order is reversed so both describe the same physical corners.
"""
from __future__ import annotations

import argparse
import glob
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("calibrate")
FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
STEREO_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-9)
MIN_PAIRS = 5
OUTLIER_FACTOR = 3.0  # a view whose rms reprojection error exceeds this times the median is dropped
OUTLIER_MIN_PX = 0.5  # ... unless it is below this anyway
# z towards the cameras instead of into the board: world = board frame rotated 180 deg about x
BOARD_TO_WORLD_FLIP = np.diag([1.0, -1.0, -1.0])


class CalibrationToolError(RuntimeError):
    """The images cannot give a calibration (too few usable pairs, mismatched sizes, ...)."""


@dataclass(frozen=True)
class StereoResult:
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray  # x_cam2 = R x_cam1 + T
    T: np.ndarray
    R1: np.ndarray  # world -> camera 1
    T1: np.ndarray
    size: tuple[int, int]  # (width, height)
    rms: float
    pairs: int
    E: np.ndarray
    F: np.ndarray


def board_points(pattern: tuple[int, int], square_m: float) -> np.ndarray:
    """Inner-corner coordinates (N, 3) in the board frame, row-major (x along a row), z = 0."""
    cols, rows = pattern
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return np.concatenate([g, np.zeros((g.shape[0], 1))], axis=1).astype(np.float32)


def find_corners(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 1, 2) float32, or None when the board is not found."""
    ok, corners = cv2.findChessboardCorners(gray, pattern, flags=FIND_FLAGS)
    if not ok:
        return None
    # The refinement window must stay inside one square, or it is pulled towards a neighbouring corner.
    c = corners.reshape(pattern[1], pattern[0], 2)
    square_px = float(min(np.linalg.norm(np.diff(c, axis=0), axis=-1).min(), np.linalg.norm(np.diff(c, axis=1), axis=-1).min()))
    half = int(np.clip(0.4 * square_px, 2, 11))
    return cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), SUBPIX_CRITERIA)


def _consistent(c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
    """View 2's corners in view 1's order (reversed when the first-to-last corner directions disagree)."""
    a, b = c1.reshape(-1, 2), c2.reshape(-1, 2)
    d1, d2 = a[-1] - a[0], b[-1] - b[0]
    return c2[::-1].copy() if float(d1 @ d2) < 0 else c2


def _mono(objs: list[np.ndarray], pts: list[np.ndarray], size: tuple[int, int]
          ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """cv2.calibrateCamera plus the rms reprojection error of every view (px)."""
    rms, K, D, rvecs, tvecs = cv2.calibrateCamera(objs, pts, size, None, None)
    errs = []
    for o, p, r, t in zip(objs, pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, D)
        errs.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1)))))
    return float(rms), K, D, np.asarray(errs)


def stereo_calibrate(left: list[np.ndarray], right: list[np.ndarray], pattern: tuple[int, int], square_m: float,
                     world: str = "cam1") -> StereoResult:
    """Calibrate from BGR or grey image pairs (same order in both lists)."""
    if len(left) != len(right):
        raise CalibrationToolError(f"{len(left)} left images but {len(right)} right images")
    obj = board_points(pattern, square_m)
    objs, pts1, pts2, kept = [], [], [], []
    size: tuple[int, int] | None = None
    for i, (a, b) in enumerate(zip(left, right)):
        ga = a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
        gb = b if b.ndim == 2 else cv2.cvtColor(b, cv2.COLOR_BGR2GRAY)
        if ga.shape != gb.shape or (size is not None and (ga.shape[1], ga.shape[0]) != size):
            raise CalibrationToolError(f"pair {i}: image sizes {ga.shape} / {gb.shape} differ from the others")
        size = (ga.shape[1], ga.shape[0])
        c1, c2 = find_corners(ga, pattern), find_corners(gb, pattern)
        if c1 is None or c2 is None:
            log.warning("pair %d: chessboard %dx%d not found in %s: skipped", i, *pattern,
                        "both views" if c1 is None and c2 is None else ("left" if c1 is None else "right"))
            continue
        objs.append(obj)
        pts1.append(c1)
        pts2.append(_consistent(c1, c2))
        kept.append(i)
    if len(objs) < MIN_PAIRS or size is None:
        raise CalibrationToolError(f"only {len(objs)} usable pairs of {len(left)}; need at least {MIN_PAIRS}")
    rms1, K1, D1, e1 = _mono(objs, pts1, size)
    rms2, K2, D2, e2 = _mono(objs, pts2, size)
    worst = np.maximum(e1, e2)
    bad = worst > max(OUTLIER_FACTOR * float(np.median(worst)), OUTLIER_MIN_PX)
    if bad.any():  # a mis-detected board (wrong corner, blur) spoils K: drop it and calibrate again
        log.warning("pairs %s dropped: per-view rms %s px (median %.3f)", [kept[i] for i in np.flatnonzero(bad)],
                    np.round(worst[bad], 2).tolist(), float(np.median(worst)))
        objs = [o for o, b in zip(objs, bad) if not b]
        pts1 = [p for p, b in zip(pts1, bad) if not b]
        pts2 = [p for p, b in zip(pts2, bad) if not b]
        kept = [k for k, b in zip(kept, bad) if not b]
        if len(objs) < MIN_PAIRS:
            raise CalibrationToolError(f"only {len(objs)} consistent pairs; need at least {MIN_PAIRS}")
        rms1, K1, D1, _ = _mono(objs, pts1, size)
        rms2, K2, D2, _ = _mono(objs, pts2, size)
    rms, K1, D1, K2, D2, R, T, E, F = cv2.stereoCalibrate(objs, pts1, pts2, K1, D1, K2, D2, size,
                                                         criteria=STEREO_CRITERIA, flags=cv2.CALIB_FIX_INTRINSIC)
    log.info("%d pairs used (%s); mono rms %.3f / %.3f px, stereo rms %.3f px, baseline %.4f m",
             len(objs), kept, rms1, rms2, rms, float(np.linalg.norm(T)))
    R1, T1 = np.eye(3), np.zeros(3)
    if world.startswith("board:"):
        k = int(world.split(":", 1)[1])
        if k not in kept:
            raise CalibrationToolError(f"--world {world}: pair {k} has no usable chessboard (used: {kept})")
        ok, rvec, tvec = cv2.solvePnP(obj, pts1[kept.index(k)], K1, D1)
        if not ok:
            raise CalibrationToolError(f"solvePnP failed on pair {k}")
        R1 = cv2.Rodrigues(rvec)[0] @ BOARD_TO_WORLD_FLIP
        T1 = tvec.reshape(3)
    elif world != "cam1":
        raise CalibrationToolError(f"--world {world!r}: use 'cam1' or 'board:<pair index>'")
    return StereoResult(K1, D1.reshape(-1), K2, D2.reshape(-1), R, T.reshape(3), R1, T1, size, float(rms),
                        len(objs), E, F)


def write_stereo_file(path: str | Path, res: StereoResult, cam_names: tuple[str, str] = ("cam0", "cam1")) -> None:
    """The stereo-pair layout read by services.camera.calibration_file.load_calibration."""
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml", ".json"):
        raise CalibrationToolError(f"{p}: the calibration file must end in .yaml, .yml or .json")
    p.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("width", int(res.size[0]))
        fs.write("height", int(res.size[1]))
        fs.startWriteStruct("cam_names", cv2.FileNode_SEQ)
        for n in cam_names:
            fs.write("", n)
        fs.endWriteStruct()
        for name in ("K1", "K2", "R", "R1", "E", "F"):
            fs.write(name, np.asarray(getattr(res, name), np.float64))
        fs.write("D1", res.D1.reshape(1, -1).astype(np.float64))
        fs.write("D2", res.D2.reshape(1, -1).astype(np.float64))
        fs.write("T", res.T.reshape(3, 1).astype(np.float64))
        fs.write("T1", res.T1.reshape(3, 1).astype(np.float64))
        fs.write("rms", float(res.rms))
        fs.write("pairs", int(res.pairs))
    finally:
        fs.release()


def _read(pattern: str) -> tuple[list[str], list[np.ndarray]]:
    paths = sorted(glob.glob(pattern))
    images = []
    for p in paths:
        img = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationToolError(f"cannot read image {p}")
        images.append(img)
    return paths, images


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="stereo chessboard calibration -> calibration file")
    ap.add_argument("--left", required=True, help="glob of camera-1 images (sorted; paired by order)")
    ap.add_argument("--right", required=True, help="glob of camera-2 images")
    ap.add_argument("--pattern", default="9x6", help="inner corners per row x per column, e.g. 9x6")
    ap.add_argument("--square-m", type=float, required=True, help="chessboard square size (m)")
    ap.add_argument("--out", required=True, help="calibration file (.yaml/.yml/.json)")
    ap.add_argument("--world", default="cam1", help="'cam1' or 'board:<pair index>' (see the module docstring)")
    ap.add_argument("--cam-names", default="cam0,cam1", help="the two camera ids")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cols, rows = (int(v) for v in args.pattern.lower().split("x"))
        names = tuple(n.strip() for n in args.cam_names.split(","))
        if len(names) != 2:
            raise CalibrationToolError("--cam-names takes exactly two ids")
        lp, left = _read(args.left)
        rp, right = _read(args.right)
        if not lp:
            raise CalibrationToolError(f"no images match {args.left!r}")
        res = stereo_calibrate(left, right, (cols, rows), args.square_m, args.world)
        write_stereo_file(args.out, res, names)  # type: ignore[arg-type]
    except (CalibrationToolError, ValueError) as exc:
        log.error("calibration failed: %s", exc)
        return 1
    if args.world == "cam1":
        log.warning("world frame = camera-1 frame (R1 = I): z is not up; use --world board:K or "
                    "replace R1/T1 with a hand-eye calibration")
    log.info("wrote %s (stereo rms %.3f px from %d pairs)", args.out, res.rms, res.pairs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
