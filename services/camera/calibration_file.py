"""Stereo calibration files in OpenCV's own format (``cv2.FileStorage``: YAML or JSON by extension).

Two layouts are read:

* **per camera** (what :func:`save_calibration` writes): ``cameras: [cam0, cam1]`` and one map per
  camera with ``width``, ``height``, ``K`` (3x3), ``dist`` (1xN, OpenCV order k1 k2 p1 p2 [k3 ...]),
  ``R`` (3x3) and ``T`` (3x1): world -> camera, x_cam = R x_world + T. World = robot base frame.
* **stereo pair** (``cv2.stereoCalibrate`` output): ``K1``, ``D1``, ``K2``, ``D2``, ``R``, ``T``
  (x_cam2 = R x_cam1 + T), ``width``, ``height``, plus ``R1``/``T1``, camera 1's world -> camera
  extrinsics (from a hand-eye or floor-marker calibration), and optional ``cam_names``. Camera 2's
  world extrinsics follow: R2 = R R1, T2 = R T1 + T.

Anything missing or ill-formed raises :class:`CalibrationFileError` naming the field.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.camera.rig import PinholeCamera
from shared.errors import WireError
from shared.messages import CameraModel


class CalibrationFileError(ValueError):
    """The calibration file is missing, unreadable or inconsistent (message names the field)."""


def _open(path: str | Path, mode: int) -> cv2.FileStorage:
    p = Path(path)
    if mode == cv2.FILE_STORAGE_READ and not p.is_file():
        raise CalibrationFileError(f"calibration file {p} does not exist")
    if p.suffix.lower() not in (".yaml", ".yml", ".json"):
        raise CalibrationFileError(f"calibration file {p} must end in .yaml, .yml or .json")
    try:
        fs = cv2.FileStorage(str(p), mode)
    except cv2.error as exc:
        raise CalibrationFileError(f"cannot parse {p}: {exc}") from None
    if not fs.isOpened():
        raise CalibrationFileError(f"cannot open {p}")
    return fs


def _mat(node: cv2.FileNode, name: str, where: str) -> np.ndarray:
    n = node.getNode(name)
    if n.empty():
        raise CalibrationFileError(f"{where}: field {name!r} missing")
    m = n.mat()
    if m is None:
        raise CalibrationFileError(f"{where}: field {name!r} is not an opencv-matrix")
    return np.asarray(m, dtype=np.float64)


def _int(node: cv2.FileNode, name: str, where: str) -> int:
    n = node.getNode(name)
    if n.empty() or not n.isInt():
        raise CalibrationFileError(f"{where}: integer field {name!r} missing")
    return int(n.real())


def _camera(cam: str, width: int, height: int, K: np.ndarray, dist: np.ndarray, R: np.ndarray,
            T: np.ndarray, where: str) -> PinholeCamera:
    try:
        m = CameraModel(cam=cam, width=width, height=height, K=K.reshape(3, 3), dist=dist.reshape(-1),
                        R=R.reshape(3, 3), t=T.reshape(3))
    except (WireError, ValueError) as exc:
        raise CalibrationFileError(f"{where}: camera {cam!r}: {exc}") from None
    return PinholeCamera.from_model(m)


def load_calibration(path: str | Path) -> list[PinholeCamera]:
    """Cameras (in file order) from a per-camera or stereo-pair calibration file."""
    fs = _open(path, cv2.FILE_STORAGE_READ)
    try:
        root = fs.root()
        where = str(path)
        names_node = fs.getNode("cameras")
        if not names_node.empty():
            if not names_node.isSeq() or names_node.size() < 1:
                raise CalibrationFileError(f"{where}: 'cameras' must be a list of camera names")
            out = []
            for i in range(names_node.size()):
                cam = names_node.at(i).string()
                node = fs.getNode(cam)
                w = f"{where}:{cam}"
                if node.empty() or not node.isMap():
                    raise CalibrationFileError(f"{where}: camera {cam!r} listed but has no map")
                out.append(_camera(cam, _int(node, "width", w), _int(node, "height", w), _mat(node, "K", w),
                                   _mat(node, "dist", w), _mat(node, "R", w), _mat(node, "T", w), w))
            return out
        if not fs.getNode("K1").empty():
            names = ["cam0", "cam1"]
            nn = fs.getNode("cam_names")
            if not nn.empty():
                names = [nn.at(i).string() for i in range(nn.size())]
                if len(names) != 2:
                    raise CalibrationFileError(f"{where}: cam_names must name exactly two cameras")
            w, h = _int(root, "width", where), _int(root, "height", where)
            R, T = _mat(root, "R", where), _mat(root, "T", where).reshape(3)
            R1, T1 = _mat(root, "R1", where), _mat(root, "T1", where).reshape(3)
            c1 = _camera(names[0], w, h, _mat(root, "K1", where), _mat(root, "D1", where), R1, T1, where)
            c2 = _camera(names[1], w, h, _mat(root, "K2", where), _mat(root, "D2", where), R @ R1,
                         R @ T1 + T, where)
            return [c1, c2]
        raise CalibrationFileError(f"{where}: neither a 'cameras' list nor a stereo pair (K1, D1, K2, D2, R, T)")
    finally:
        fs.release()


def save_calibration(path: str | Path, cameras: list[PinholeCamera]) -> None:
    """Write the per-camera layout (YAML or JSON by extension)."""
    fs = _open(path, cv2.FILE_STORAGE_WRITE)
    try:
        fs.startWriteStruct("cameras", cv2.FileNode_SEQ)
        for c in cameras:
            fs.write("", c.cam)
        fs.endWriteStruct()
        for c in cameras:
            fs.startWriteStruct(c.cam, cv2.FileNode_MAP)
            fs.write("width", int(c.width))
            fs.write("height", int(c.height))
            fs.write("K", np.asarray(c.K, np.float64))
            fs.write("dist", np.asarray(c.dist, np.float64).reshape(1, -1))
            fs.write("R", np.asarray(c.R, np.float64))
            fs.write("T", np.asarray(c.t, np.float64).reshape(3, 1))
            fs.endWriteStruct()
    finally:
        fs.release()
