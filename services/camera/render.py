"""OpenCV renderer of the simulated cell: floor grid and capsule mannequins, far to near.

For plumbing and visualisation only: a COCO pose model does not see this mannequin (pose2d notes
§3.5), so the simulated detector works from the ground truth, never from these pixels.
"""
from __future__ import annotations

import cv2
import numpy as np

from services.camera.rig import MIN_DEPTH_M, PinholeCamera
from shared.base_pose import WORLD_ORIGIN, BasePose
from shared.joints import JOINT_INDEX as J

# (joint a, joint b, radius m, BGR colour): left limbs blue-ish, right limbs orange-ish.
_LEFT, _RIGHT, _MID = (200, 120, 40), (40, 130, 230), (150, 150, 150)
CAPSULES: tuple[tuple[int, int, float, tuple[int, int, int]], ...] = (
    (J["l_hip"], J["l_knee"], 0.07, _LEFT), (J["l_knee"], J["l_ankle"], 0.055, _LEFT),
    (J["r_hip"], J["r_knee"], 0.07, _RIGHT), (J["r_knee"], J["r_ankle"], 0.055, _RIGHT),
    (J["l_shoulder"], J["l_elbow"], 0.05, _LEFT), (J["l_elbow"], J["l_wrist"], 0.04, _LEFT),
    (J["r_shoulder"], J["r_elbow"], 0.05, _RIGHT), (J["r_elbow"], J["r_wrist"], 0.04, _RIGHT),
    (J["l_shoulder"], J["r_shoulder"], 0.06, _MID), (J["l_hip"], J["r_hip"], 0.07, _MID),
)
TORSO = (J["l_shoulder"], J["r_shoulder"], J["r_hip"], J["l_hip"])
HEAD_RADIUS = 0.11
_OUTLINE = (40, 40, 40)
_BG = (235, 232, 226)
_GRID = (175, 170, 165)
_AA = cv2.LINE_AA
_SHIFT = 4  # sub-pixel bits for cv2 drawing
_ONE = 1 << _SHIFT


def _pt(uv: np.ndarray) -> tuple[int, int]:
    return int(round(uv[0] * _ONE)), int(round(uv[1] * _ONE))


class CellRenderer:
    """Renders one camera's view. The static background (floor grid, robot base mark) is drawn
    once; each frame copies it and paints the people."""

    def __init__(self, camera: PinholeCamera, grid_step: float = 0.5,
                 extent: tuple[float, float, float, float] = (-1.5, 4.5, -3.0, 3.0),
                 base: BasePose = WORLD_ORIGIN) -> None:
        self.camera = camera  # in the world; the floor grid and base mark are drawn in the cell frame at ``base``
        self.base = base
        self.f = float(camera.K[0, 0])
        self.background = self._background(grid_step, extent)

    def _polyline(self, img: np.ndarray, pts: np.ndarray, color: tuple[int, int, int], thick: int) -> None:
        uv, z, _ = self.camera.project(pts)
        front = z > MIN_DEPTH_M
        # Split into runs in front of the camera; distortion makes far-off-image pixels wild, skip them.
        lim = 4 * max(self.camera.width, self.camera.height)
        ok = front & (np.abs(uv) < lim).all(axis=1)
        run: list[tuple[int, int]] = []
        for good, p in zip(ok, uv):
            if good:
                run.append(_pt(p))
            elif run:
                self._draw_run(img, run, color, thick)
                run = []
        if run:
            self._draw_run(img, run, color, thick)

    @staticmethod
    def _draw_run(img: np.ndarray, run: list[tuple[int, int]], color: tuple[int, int, int], thick: int) -> None:
        if len(run) >= 2:
            cv2.polylines(img, [np.array(run, np.int32)], False, color, thick, _AA, _SHIFT)

    def _cell_polyline(self, img: np.ndarray, pts_cell: np.ndarray, color: tuple[int, int, int], thick: int) -> None:
        self._polyline(img, self.base.to_world(pts_cell), color, thick)

    def _background(self, step: float, extent: tuple[float, float, float, float]) -> np.ndarray:
        c = self.camera
        img = np.full((c.height, c.width, 3), _BG, np.uint8)
        x0, x1, y0, y1 = extent
        s = np.linspace(0.0, 1.0, 40)
        for x in np.arange(x0, x1 + 1e-9, step):
            self._cell_polyline(img, np.stack([np.full_like(s, x), y0 + (y1 - y0) * s, np.zeros_like(s)], 1), _GRID, 1)
        for y in np.arange(y0, y1 + 1e-9, step):
            self._cell_polyline(img, np.stack([x0 + (x1 - x0) * s, np.full_like(s, y), np.zeros_like(s)], 1), _GRID, 1)
        # Robot base: a dark ring of 0.2 m radius round the base origin, and its x axis in red.
        a = np.linspace(0, 2 * np.pi, 48)
        self._cell_polyline(img, np.stack([0.2 * np.cos(a), 0.2 * np.sin(a), np.zeros_like(a)], 1), (60, 60, 60), 2)
        self._cell_polyline(img, np.stack([0.5 * s, 0 * s, 0 * s], 1), (40, 40, 200), 2)
        return img

    def render(self, people: list[np.ndarray]) -> np.ndarray:
        """BGR image [H, W, 3] of the people (each [13, 3] m) over the background."""
        img = self.background.copy()
        items: list[tuple[float, int, object]] = []  # (depth, order, drawing) painted far to near
        for joints in people:
            uv, z, _ = self.camera.project(joints)
            if (z <= MIN_DEPTH_M).all():
                continue
            for a, b, r, col in CAPSULES:
                if z[a] > MIN_DEPTH_M and z[b] > MIN_DEPTH_M:
                    zm = 0.5 * (z[a] + z[b])
                    items.append((zm, len(items), ("bone", uv[a], uv[b], r / zm, col)))
            if (z[list(TORSO)] > MIN_DEPTH_M).all():
                items.append((float(z[list(TORSO)].mean()) + 0.02, len(items), ("torso", uv[list(TORSO)])))
            h = J["head"]
            if z[h] > MIN_DEPTH_M:
                items.append((float(z[h]), len(items), ("head", uv[h], HEAD_RADIUS / z[h])))
        items.sort(key=lambda it: (-it[0], it[1]))
        for _, _, d in items:
            self._paint(img, d)
        return img

    def _paint(self, img: np.ndarray, d: tuple) -> None:  # type: ignore[type-arg]
        kind = d[0]
        if kind == "bone":
            _, a, b, r_over_z, col = d
            w = max(int(round(2.0 * self.f * r_over_z)), 2)
            cv2.line(img, _pt(a), _pt(b), _OUTLINE, w + 2, _AA, _SHIFT)
            cv2.line(img, _pt(a), _pt(b), col, w, _AA, _SHIFT)
        elif kind == "torso":
            poly = np.array([_pt(p) for p in d[1]], np.int32)
            cv2.fillPoly(img, [poly], (120, 160, 120), _AA, _SHIFT)
            cv2.polylines(img, [poly], True, _OUTLINE, 2, _AA, _SHIFT)
        else:
            _, c, r_over_z = d
            r = max(int(round(self.f * r_over_z * _ONE)), _ONE)
            cv2.circle(img, _pt(c), r, (170, 200, 230), -1, _AA, _SHIFT)
            cv2.circle(img, _pt(c), r, _OUTLINE, 2, _AA, _SHIFT)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed for a JPEG frame")
    return buf.tobytes()
