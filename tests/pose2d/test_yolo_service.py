"""The pose2d service with the real image backend (YOLO26-pose) as a process on a real router: camera
frame pairs in, one Roster per processed pair out (source 'yolo'), so a shield can tell that the cameras
saw an empty cell. A random-weight model at default initialisation detects nobody in these images, which
is the empty-cell case; detection quality needs real weights (docs/pose2d.md). A dark or frozen view is
named in the roster as blind (view_health.py): no detection there is no empty cell. A frame of another size
than its camera's calibration is refused (no tick, so no roster: the shield stops on silence).

Needs the optional extra (requirements-yolo.txt; ``make test`` runs it in ``.venv-yolo``); skipped
otherwise."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import cv2
import numpy as np

from tests.pose2d.yolo_env import require_ultralytics

require_ultralytics("YOLO service test")
import torch  # noqa: E402
from ultralytics.nn.tasks import PoseModel  # noqa: E402

from shared import keys  # noqa: E402
from shared.codec import decode, encode  # noqa: E402
from shared.messages import Frame, Pose3D, Roster  # noqa: E402
from tests.conftest import ROOT  # noqa: E402
from tests.pose2d.rig import rig  # noqa: E402

W, H = 320, 240


def test_yolo_backend_publishes_a_roster_per_frame_pair(router_endpoint, client_factory, tmp_path):
    torch.manual_seed(0)
    ckpt = tmp_path / "pose.pt"
    torch.save({"model": PoseModel("yolo26n-pose.yaml", nc=1, verbose=False).eval()}, ckpt)
    calib = rig()
    calib = calib.model_copy(update={"cameras": [c.model_copy(update={"width": W, "height": H})
                                                 for c in calib.cameras]})
    session = client_factory()
    queryable = session.declare_queryable(keys.CALIBRATION, lambda q: q.reply(keys.CALIBRATION, encode(calib)))
    lock = threading.Lock()
    rosters: list[Roster] = []
    poses: list[Pose3D] = []
    on_roster = lambda s: rosters.append(decode(Roster, s.payload.to_bytes()))  # noqa: E731
    subs = [session.declare_subscriber(keys.ALL_POSE_ROSTERS, on_roster),
            session.declare_subscriber(keys.ALL_POSE3D, lambda s: poses.append(decode(Pose3D, s.payload.to_bytes())))]
    cams = [c.cam for c in calib.cameras]
    pubs = {c: session.declare_publisher(keys.camera_frame(c)) for c in cams}
    env = {**os.environ, "PYTHONPATH": str(ROOT), "YOLO_OFFLINE": "1", "YOLO_CONFIG_DIR": str(tmp_path / "ul")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.pose2d", "--zenoh-connect", router_endpoint, "--backend", "yolo",
         "--weights", str(ckpt), "--device", "cpu", "--imgsz", "160", "--cross-view", "fixed"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rng = np.random.default_rng(0)
    # a scene with structure (smooth blobs) and a sensor's noise, so consecutive frames differ
    scene = cv2.resize(rng.uniform(40, 220, (6, 8, 3)), (W, H), interpolation=cv2.INTER_CUBIC)
    frozen = None
    sent, sent_in = 0, {}  # capture stamp -> (phase, index of the frame within its phase)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            with lock:
                n = len(rosters)
            phase = "seeing" if n < 20 else "dark" if n < 30 else "frozen" if n < 40 else "resized"
            if phase == "resized" and sum(p == phase for p, _ in sent_in.values()) >= 10:
                phase = "rekeyed"  # no roster comes of a resized pair, so these follow by count
            if phase == "rekeyed" and sum(p == phase for p, _ in sent_in.values()) >= 10:
                break
            stamp = time.time()
            sent_in[stamp] = (phase, sum(p == phase for p, _ in sent_in.values()))
            for c in cams:
                img = np.clip(scene + 2.0 * rng.standard_normal(scene.shape), 0, 255).astype(np.uint8)
                if phase == "dark" and c == cams[0]:
                    img = np.clip(6 + 2.0 * rng.standard_normal(scene.shape), 0, 255).astype(np.uint8)
                if phase == "frozen" and c == cams[1]:
                    frozen = img if frozen is None else frozen  # the driver hands out the same buffer
                    img = frozen
                if phase == "resized" and c == cams[1]:  # reconfigured after calibration: not its camera model
                    img = cv2.resize(img, (2 * W, 2 * H))
                on = cams[0] if phase == "rekeyed" else c  # cam1's frames on cam0's key: not cam0's frames
                pubs[on].put(encode(Frame(seq=sent, stamp=stamp, cam=c, width=img.shape[1], height=img.shape[0],
                                         encoding="bgr8", data=img.tobytes(), source="file")))
            sent += 1
            time.sleep(0.1)
        time.sleep(1.0)  # whatever the service makes of the last frames arrives
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        for s in subs:
            s.undeclare()
        queryable.undeclare()
        for p in pubs.values():
            p.undeclare()
    assert len(rosters) >= 40, err[-3000:]
    assert all(r.source == "yolo" for r in rosters)
    assert all(r.humans == [] and r.unaccounted == 0 for r in rosters) and not poses  # nobody detected
    assert [r.seq for r in rosters] == list(range(rosters[0].seq, rosters[0].seq + len(rosters)))
    assert len({r.stamp for r in rosters}) == len(rosters)  # one per pair, each a capture stamp
    # a blind view is named in the roster (so no shield calls the cell empty): dark cam0, then frozen cam1
    expected = {"seeing": {}, "dark": {cams[0]: "low_contrast"}, "frozen": {cams[1]: "frozen"}}
    for r in rosters:
        phase, k = sent_in[r.stamp]
        want = {} if phase == "frozen" and k < 2 else expected[phase]  # frozen from the third copy on
        assert r.blind_views == want, (phase, k, r.blind_views)
    assert {sent_in[r.stamp][0] for r in rosters} == set(expected)  # and none from a resized or rekeyed pair
    assert "rejected shape" in err and f"calibrated for {W}x{H}" in err, err[-3000:]
    assert "rejected key" in err and f"belongs on {keys.camera_frame(cams[1])}" in err, err[-3000:]
