"""A view whose image cannot show a person (covered, dark, glare, frozen) is blind: its detections are not
used and the roster names it, so no shield takes "nobody detected" for an empty cell. Also the image loop's
other input checks: a frame of another size than calibrated, or on another camera's key, is refused."""
from __future__ import annotations

import logging
import threading
import time

import cv2
import numpy as np
import pytest

from services.camera.render import CellRenderer, encode_jpeg
from services.camera.rig import sim_rig
from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import StereoInput
from services.pose2d.image_loop import stereo_input
from services.pose2d.service import Pose2DNode
from services.pose2d.view_health import ViewHealth, contrast
from shared import keys
from shared.codec import decode
from shared.messages import Frame, Roster
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, rig, sim_truth

RNG = np.random.default_rng(0)
W, H = 640, 480


def cell_image(seed: int = 0) -> np.ndarray:
    """The simulated cell's bare floor (the least structured scene we ship) with sensor noise."""
    img = CellRenderer(sim_rig(["cam0"], W, H)[0]).render([]).astype(float)
    return np.clip(img + 2.0 * np.random.default_rng(seed).standard_normal(img.shape), 0, 255).astype(np.uint8)


def noise(mean: float, std: float) -> np.ndarray:
    return np.clip(mean + std * RNG.standard_normal((H, W, 3)), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("what, image, blind", [
    ("the bare simulated floor", cell_image(), False),
    ("a dark room (sensor noise only)", noise(10, 3), True),
    ("a covered lens", np.full((H, W, 3), 40, np.uint8), True),
    ("glare", noise(250, 3), True),
    ("snow (uniform noise, no scene)", RNG.integers(0, 256, (H, W, 3), dtype=np.uint8), True),
])
def test_low_contrast_is_blind_and_a_real_scene_is_not(what, image, blind):
    got = ViewHealth().check("cam0", image)
    assert got == ("low_contrast" if blind else ""), f"{what}: contrast {contrast(image):.2f}"


def test_the_default_threshold_lies_between_the_bare_floor_and_noise():
    floor = min(contrast(cell_image(s)) for s in range(3))
    snow = contrast(RNG.integers(0, 256, (H, W, 3), dtype=np.uint8))
    assert snow < ViewHealth().min_contrast < floor, (snow, floor)


def test_a_repeated_image_is_frozen_from_the_nth_copy_and_sees_again_on_a_new_one():
    h = ViewHealth(frozen_frames=3)
    img = cell_image()
    assert [h.check("cam0", img.copy()) for _ in range(4)] == ["", "", "frozen", "frozen"]
    assert h.check("cam1", img.copy()) == ""  # per camera
    assert h.check("cam0", cell_image(1)) == ""
    assert ViewHealth(frozen_frames=0).check("cam0", img) == ""  # checks off
    assert ViewHealth(min_contrast=0).check("cam0", noise(0, 0)) == ""


def test_simulated_frames_may_repeat_but_may_not_be_dark():
    h = ViewHealth()
    img = CellRenderer(sim_rig(["cam0"], W, H)[0]).render([])  # the renderer draws noise-free
    assert [h.check("cam0", img, "simulated") for _ in range(5)] == [""] * 5
    assert h.check("cam0", np.zeros_like(img), "simulated") == "low_contrast"


def test_frozen_frames_of_one_is_refused():
    with pytest.raises(ValueError, match="view_frozen_frames"):
        Pose2DSettings(view_frozen_frames=1)


def frame(cam: str, seq: int, img: np.ndarray, encoding: str = "jpeg") -> Frame:
    data = encode_jpeg(img, 90) if encoding == "jpeg" else img.tobytes()
    return Frame(seq=seq, stamp=time.time(), cam=cam, width=W, height=H, encoding=encoding, data=data, source="file")


@pytest.mark.parametrize("encoding", ["jpeg", "bgr8"])
def test_stereo_input_names_the_blind_views_of_a_frame_pair(encoding):
    h = ViewHealth()
    cams = ("cam0", "cam1")
    still = cell_image(5)
    ticks = [stereo_input([frame("cam0", k, cell_image(10 + k), encoding), frame("cam1", k, still, encoding)], cams, h)
             for k in range(3)]
    assert [t.blind for t in ticks] == [{}, {}, {"cam1": "frozen"}]  # JPEG of the same buffer: the same bytes
    dark = stereo_input([frame("cam0", 3, noise(5, 2), encoding), frame("cam1", 3, cell_image(7), encoding)], cams, h)
    assert dark.blind == {"cam0": "low_contrast"} and set(dark.images) == set(cams)


def test_a_frame_of_another_size_than_calibrated_is_refused():
    from services.pose2d.image_loop import SizeMismatch

    pair = [frame("cam0", 0, cell_image(1)), frame("cam1", 0, cell_image(2))]
    sizes = {"cam0": (W, H), "cam1": (W, H)}
    assert stereo_input(pair, ("cam0", "cam1"), ViewHealth(), sizes).blind == {}
    with pytest.raises(SizeMismatch, match=r"cam1 seq=0 is 640x480, calibrated for 1280x720"):
        stereo_input(pair, ("cam0", "cam1"), ViewHealth(), {**sizes, "cam1": (1280, 720)})


def test_a_frame_on_another_cameras_key_is_not_that_camera():
    from services.pose2d.image_loop import from_its_camera
    from shared.inbox import Received

    f = frame("cam1", 0, cell_image(1))
    assert from_its_camera(Received(keys.camera_frame("cam1"), f, time.time(), time.monotonic()))
    assert not from_its_camera(Received(keys.camera_frame("cam0"), f, time.time(), time.monotonic()))


def test_a_blind_view_drops_its_detections_and_the_roster_names_it(client_factory, caplog):
    """The real pose2d node (simulated detector, real session): with cam 'left' blind the person both views
    see becomes a one-view person (kept on their ray, OOD), and the tick's roster lists the blind view."""
    calib = rig()
    session = client_factory()
    rosters: list[Roster] = []
    lock = threading.Lock()

    def on_roster(sample) -> None:
        with lock:
            rosters.append(decode(Roster, sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.ALL_POSE_ROSTERS, on_roster)
    counters = Counters()
    node = Pose2DNode(session, Pose2DSettings(ood_rate=0.0, cross_view="fixed"), calib, counters,
                      logging.getLogger("test.pose2d"), "blindtest")
    cams = node.estimator.cams
    t0 = time.time()
    try:
        with caplog.at_level(logging.INFO, "test.pose2d"):
            poses = []
            for k, blind in enumerate([{}, {"left": "frozen"}, {"left": "frozen"}, {}]):
                tr = sim_truth(calib, STANDING, k, stamp=t0 + 0.04 * k)
                poses.append(node.on_tick(StereoInput(stamp=tr.stamp, seq=k, cams=cams, truths=(tr,), blind=blind)))
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                with lock:
                    if len(rosters) >= 4:
                        break
                time.sleep(0.02)
    finally:
        sub.undeclare()
        node.close()
    assert [len(p) for p in poses] == [1, 1, 1, 1] and len({p[0].human for p in poses}) == 1
    assert [p[0].ood for p in poses] == [False, True, True, False]
    assert poses[1][0].ood_reason == "missing_person"  # seen by 'right' only: no 3D, the track kept on its ray
    with lock:
        got = sorted(rosters, key=lambda r: r.seq)
    assert [r.blind_views for r in got] == [{}, {"left": "frozen"}, {"left": "frozen"}, {}]
    assert all(r.humans == [poses[0][0].human] for r in got)
    assert counters.get("view.blind.frozen") == 2
    logs = [r.getMessage() for r in caplog.records]
    assert sum("is blind (frozen)" in m for m in logs) == 1 and sum("sees again at seq=3" in m for m in logs) == 1


def test_the_contrast_cli_reports_each_image_and_fails_on_a_blind_one(tmp_path, caplog):
    from services.pose2d.view_health import main

    cv2.imwrite(str(tmp_path / "cell.png"), cell_image())
    cv2.imwrite(str(tmp_path / "dark.png"), noise(8, 2))
    with caplog.at_level(logging.INFO, "view_health"):
        assert main([str(tmp_path / "cell.png")]) == 0
        assert main([str(tmp_path / "cell.png"), str(tmp_path / "dark.png")]) == 1
    out = "\n".join(r.getMessage() for r in caplog.records)
    assert "dark.png: contrast" in out and "BLIND: low_contrast" in out and out.count("sees at 2.5") == 2


def test_a_flickering_view_does_not_flood_the_log(client_factory, caplog):
    from services.pose2d.service import VIEW_LINES_PER_WINDOW

    calib = rig()
    node = Pose2DNode(client_factory(), Pose2DSettings(ood_rate=0.0, cross_view="fixed"), calib, Counters(),
                      logging.getLogger("test.pose2d.flicker"), "flicker")
    t0 = time.time()
    try:
        with caplog.at_level(logging.INFO, "test.pose2d.flicker"):
            for k in range(40):  # blind every other capture
                tr = sim_truth(calib, STANDING, k, stamp=t0 + 0.04 * k)
                node.on_tick(StereoInput(stamp=tr.stamp, seq=k, cams=node.estimator.cams, truths=(tr,),
                                         blind={"left": "low_contrast"} if k % 2 else {}))
    finally:
        node.close()
    lines = [r.getMessage() for r in caplog.records if "camera left" in r.getMessage()]
    assert len(lines) == VIEW_LINES_PER_WINDOW and node.counters.get("view.blind.low_contrast") == 20
    assert node._unlogged["left"] == 39 - VIEW_LINES_PER_WINDOW  # said on the next line that is due
