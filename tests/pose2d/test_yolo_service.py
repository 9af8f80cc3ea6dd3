"""The pose2d service with the real image backend (YOLO26-pose) as a process on a real router: camera
frame pairs in, one Roster per processed pair out (source 'yolo'), so a shield can tell that the cameras
saw an empty cell. A random-weight model at default initialisation detects nobody in these images, which
is the empty-cell case; detection quality needs real weights (docs/pose2d.md).

Needs the optional extra (requirements-yolo.txt; ``make test`` runs it in ``.venv-yolo``); skipped
otherwise."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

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
    sent = 0
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            stamp = time.time()
            for c in cams:
                img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
                pubs[c].put(encode(Frame(seq=sent, stamp=stamp, cam=c, width=W, height=H, encoding="bgr8",
                                         data=img.tobytes(), source="file")))
            sent += 1
            with lock:
                if len(rosters) >= 20:
                    break
            time.sleep(0.1)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        for s in subs:
            s.undeclare()
        queryable.undeclare()
        for p in pubs.values():
            p.undeclare()
    assert len(rosters) >= 20, err[-3000:]
    assert all(r.source == "yolo" for r in rosters)
    assert all(r.humans == [] and r.unaccounted == 0 for r in rosters) and not poses  # nobody detected
    assert [r.seq for r in rosters] == list(range(rosters[0].seq, rosters[0].seq + len(rosters)))
    assert len({r.stamp for r in rosters}) == len(rosters)  # one per pair, each a capture stamp
