"""Renderer: non-trivial images where the person is, the empty cell is the background, timing."""
from __future__ import annotations

import time

import cv2
import numpy as np

from services.camera.render import CellRenderer, encode_jpeg
from services.camera.rig import sim_rig
from services.camera.simulation import build_scene
from shared.joints import JOINT_INDEX as J


def test_render_shows_the_person_where_it_projects() -> None:
    cams = sim_rig(["cam0", "cam1"])
    joints = build_scene("approach_reach", seed=0).poses_at(2.0)["h0"]
    for cam in cams:
        r = CellRenderer(cam)
        empty = r.render([])
        np.testing.assert_array_equal(empty, r.background)
        assert (r.background.std(axis=(0, 1)) > 1).all()  # the floor grid is drawn
        img = r.render([joints])
        assert img.shape == (480, 640, 3) and img.dtype == np.uint8
        changed = np.abs(img.astype(int) - empty).sum(axis=2) > 30
        assert changed.sum() > 1500  # a mannequin ~3 m away covers thousands of pixels
        uv, _, vis = cam.project(joints)
        assert vis.all()
        for j in ("head", "l_knee", "r_knee"):
            u, v = np.round(uv[J[j]]).astype(int)
            assert changed[v - 2:v + 3, u - 2:u + 3].any(), j
        # Nothing is drawn far from the person's bounding box (+ the thickest capsule).
        lo, hi = uv.min(0) - 40, uv.max(0) + 40
        ys, xs = np.nonzero(changed)
        assert (xs >= lo[0]).all() and (xs <= hi[0]).all() and (ys >= lo[1]).all() and (ys <= hi[1]).all()


def test_jpeg_round_trip_and_two_frame_budget() -> None:
    cams = sim_rig(["cam0", "cam1"])
    rs = [CellRenderer(c) for c in cams]
    scene = build_scene("two_person", seed=0)
    times = []
    for k in range(25):
        t0 = time.perf_counter()
        people = list(scene.poses_at(k * 0.04 + 3.0).values())
        jpegs = [encode_jpeg(r.render(people), 80) for r in rs]
        times.append(time.perf_counter() - t0)
    img = cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    # Budget: one 25 Hz period is 40 ms; the median tick (2 renders + 2 JPEGs) must fit easily even
    # on a loaded 2-core machine (measured ~10 ms there).
    assert float(np.median(times)) < 0.040
