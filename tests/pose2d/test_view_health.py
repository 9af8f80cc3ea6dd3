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
from services.pose2d.view_health import ViewHealth, contrast, load_references, occluded_share, structure
from shared import keys
from shared.codec import decode, encode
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


def covered(img: np.ndarray, x0: int, x1: int, y0: int = 0, y1: int = H) -> np.ndarray:
    out = img.copy()
    out[y0:y1, x0:x1] = 60  # tape, a hand, a box in front of the lens: uniform
    return out


def test_a_partly_covered_lens_keeps_its_contrast_but_not_the_references_structure():
    ref_img = cell_image(20)
    h = ViewHealth(min_contrast=0, references={"cam0": structure(ref_img)})  # the occlusion check alone
    half = covered(cell_image(21), 0, W // 2)
    assert contrast(half) > 2 * ViewHealth.min_contrast  # the contrast check passes it
    assert h.check("cam0", half) == "occluded" and occluded_share(half, structure(ref_img)) > 0.4
    assert ViewHealth().check("cam0", half) == ""  # without a reference: not checked
    seen = {
        "the empty cell again": cell_image(22),
        "half the light": (cell_image(23) * 0.5).astype(np.uint8),  # (the bare floor's contrast check fails it)
        "a person in front of the floor": CellRenderer(sim_rig(["cam0"], W, H)[0]).render([STANDING]),
        "a small corner covered": covered(cell_image(24), 0, 160, 0, 120),
    }
    for what, img in seen.items():
        assert h.check("cam0", img) == "", (what, occluded_share(img, h.references["cam0"]))


def test_references_are_checked_at_start(tmp_path):
    sizes = {"cam0": (W, H), "cam1": (W, H)}
    cv2.imwrite(str(tmp_path / "cam0.png"), cell_image(30))
    with pytest.raises(ValueError, match="cam1.png: missing"):
        load_references(str(tmp_path), sizes)
    cv2.imwrite(str(tmp_path / "cam1.png"), cv2.resize(cell_image(31), (320, 240)))
    with pytest.raises(ValueError, match="is 320x240, camera cam1 is calibrated for 640x480"):
        load_references(str(tmp_path), sizes)
    cv2.imwrite(str(tmp_path / "cam1.png"), np.full((H, W, 3), 50, np.uint8))
    with pytest.raises(ValueError, match="no structure"):
        load_references(str(tmp_path), sizes)
    cv2.imwrite(str(tmp_path / "cam1.png"), cell_image(32))
    refs = load_references(str(tmp_path), sizes)
    assert set(refs) == {"cam0", "cam1"} and refs["cam0"].shape == (15, 20)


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


def test_the_cli_reports_each_image_and_fails_on_a_blind_one(tmp_path, caplog):
    from services.pose2d.view_health import main

    cv2.imwrite(str(tmp_path / "cell.png"), cell_image())
    cv2.imwrite(str(tmp_path / "dark.png"), noise(8, 2))
    cv2.imwrite(str(tmp_path / "half.png"), covered(cell_image(1), 0, W // 2))
    with caplog.at_level(logging.INFO, "view_health"):
        assert main([str(tmp_path / "cell.png")]) == 0
        assert main([str(tmp_path / "cell.png"), str(tmp_path / "dark.png")]) == 1
        assert main([str(tmp_path / "half.png")]) == 0  # contrast alone
        assert main([str(tmp_path / "half.png"), "--reference", str(tmp_path / "cell.png")]) == 1
    out = [r.getMessage() for r in caplog.records]
    assert sum("sees" in m for m in out) == 3 and sum("BLIND" in m for m in out) == 2
    assert any("dark.png: contrast" in m and "BLIND" in m for m in out)
    assert any("half.png" in m and "occluded 0." in m and "BLIND" in m for m in out)


def test_the_cli_saves_one_reference_frame_per_camera_from_the_wire(router_endpoint, client_factory, tmp_path):
    from services.pose2d.view_health import save_frames

    session = client_factory()
    pubs = {c: session.declare_publisher(keys.camera_frame(c)) for c in ("cam0", "cam1")}
    images = {c: cell_image(40 + k) for k, c in enumerate(pubs)}
    stop = threading.Event()

    def publish() -> None:
        k = 0
        while not stop.is_set():
            for c, pub in pubs.items():
                pub.put(encode(frame(c, k, images[c], "bgr8")))
            k += 1
            time.sleep(0.05)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        saved = save_frames(str(tmp_path / "refs"), [router_endpoint], timeout_s=1.5)
    finally:
        stop.set()
        t.join()
        for pub in pubs.values():
            pub.undeclare()
    assert saved == ["cam0", "cam1"]
    for c in saved:
        assert np.array_equal(cv2.imread(str(tmp_path / "refs" / f"{c}.png")), images[c])  # PNG: lossless
    assert set(load_references(str(tmp_path / "refs"), {"cam0": (W, H), "cam1": (W, H)})) == {"cam0", "cam1"}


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


def test_the_service_refuses_an_unusable_reference_before_it_is_ready(client_factory, tmp_path):
    from services.pose2d.image_loop import make_view_health

    calib = rig()
    node = Pose2DNode(client_factory(), Pose2DSettings(ood_rate=0.0, cross_view="fixed"), calib, Counters(),
                      logging.getLogger("test.pose2d.refs"), "refs")
    log = logging.getLogger("test.pose2d.refs")
    try:
        assert make_view_health(Pose2DSettings(), node, log).references == {}  # no directory: no check
        with pytest.raises(ValueError, match="left.png: missing"):
            make_view_health(Pose2DSettings(view_reference_dir=str(tmp_path)), node, log)
        for c in calib.cameras:
            cv2.imwrite(str(tmp_path / f"{c.cam}.png"), cv2.resize(cell_image(50), (c.width, c.height)))
        health = make_view_health(Pose2DSettings(view_reference_dir=str(tmp_path), view_max_occluded=0.2), node, log)
        assert set(health.references) == {"left", "right"} and health.max_occluded == 0.2
    finally:
        node.close()
