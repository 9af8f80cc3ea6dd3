"""The camera service over a real Zenoh router: calibration queryable, frames + truth, real backends."""
from __future__ import annotations

import collections
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from services.camera.calibration_server import serve_calibration
from services.camera.calibration_file import save_calibration
from services.camera.config import CameraSettings
from services.camera.rig import calibration, sim_rig
from services.camera.stream import run
from shared import keys
from shared.codec import decode
from shared.messages import Calibration, Frame, SimTruth
from shared.metrics import Counters
from shared.service import ServiceContext
from shared.zenoh_session import ZenohConfig
from tests.camera.test_sources import write_clip

ROOT = Path(__file__).resolve().parents[2]


def get_calibration(session, timeout_s: float = 5.0) -> Calibration | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(keys.CALIBRATION, timeout=1.0):
            if reply.ok is not None:
                return decode(Calibration, reply.ok.payload.to_bytes())
        time.sleep(0.1)
    return None


def test_calibration_queryable_over_a_router(client_factory) -> None:
    server, client = client_factory(), client_factory()
    cams = sim_rig(["cam0", "cam1"], distortion=True)
    q = serve_calibration(server, calibration(cams), Counters(), logging.getLogger("test"))
    try:
        got = get_calibration(client)
        assert got is not None
        assert [c.cam for c in got.cameras] == ["cam0", "cam1"]
        np.testing.assert_array_equal(got.camera("cam1").R, cams[1].R)
        np.testing.assert_array_equal(got.camera("cam0").dist, cams[0].dist)
    finally:
        q.undeclare()


class Recorder:
    def __init__(self, session) -> None:
        self.msgs: dict[str, list] = collections.defaultdict(list)
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(keys.ALL_FRAMES, self.on),
                     session.declare_subscriber(keys.ALL_SIM_TRUTH, self.on)]

    def on(self, sample) -> None:
        k = str(sample.key_expr)
        m = decode(Frame if k.endswith("/frame") else SimTruth, sample.payload.to_bytes())
        with self.lock:
            self.msgs[k].append(m)


def test_sim_service_process_publishes_frames_and_truth_in_step(router_endpoint, client_factory) -> None:
    """``python -m services.camera`` as a real process: 25 Hz, same stamp/seq for frames and truth."""
    client = client_factory()
    rec = Recorder(client)
    env = dict(os.environ, PYTHONPATH=str(ROOT), HRC_CAMERA_SEED="4")
    proc = subprocess.Popen([sys.executable, "-m", "services.camera", "--duration", "4",
                             "--zenoh-connect", router_endpoint], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        cal = None
        deadline = time.monotonic() + 10
        while cal is None and time.monotonic() < deadline and proc.poll() is None:
            cal = get_calibration(client, 1.0)
        assert cal is not None
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err.decode()[-2000:]
    frames0 = rec.msgs[keys.camera_frame("cam0")]
    frames1 = rec.msgs[keys.camera_frame("cam1")]
    truth = rec.msgs[keys.sim_truth("h0")]
    assert len(truth) >= 40, len(truth)
    stamps = np.array([m.stamp for m in truth])
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 23.0 < rate < 27.0
    assert all(np.diff([m.seq for m in truth]) >= 1)
    by_seq = {m.seq: m.stamp for m in truth}
    for f in frames0 + frames1:
        assert f.encoding == "jpeg" and f.source == "simulated"
        if f.seq in by_seq:
            assert f.stamp == by_seq[f.seq]
    common = set(by_seq) & {f.seq for f in frames0} & {f.seq for f in frames1}
    assert len(common) >= 0.9 * len(truth)
    t = truth[-1]
    assert t.scenario == "approach_reach" and t.cams == ["cam0", "cam1"]
    # The published 2D truth is the projection of the published 3D truth with the served calibration.
    from services.camera.rig import PinholeCamera
    for c, cam in enumerate(cal.cameras):
        np.testing.assert_allclose(PinholeCamera.from_model(cam).project(t.joints)[0], t.joints2d[c], atol=1e-9)


def _run_in_thread(settings: CameraSettings, endpoint: str, session, seconds: float) -> ServiceContext:
    ctx = ServiceContext("camera", "test", settings, ZenohConfig(connect=[endpoint]), session,
                         logging.getLogger("camera-test"), threading.Event())
    th = threading.Thread(target=run, args=(ctx,), daemon=True)
    th.start()
    time.sleep(seconds)
    ctx.stop.set()
    th.join(timeout=5)
    assert not th.is_alive()
    return ctx


def test_truth_only_mode(router_endpoint, client_factory) -> None:
    server, client = client_factory(), client_factory()
    rec = Recorder(client)
    time.sleep(0.3)
    ctx = _run_in_thread(CameraSettings(render=False, scenario="two_person"), router_endpoint, server, 2.0)
    assert ctx.counters.get("published.frame") == 0
    for h in ("h0", "h1"):
        stamps = [m.stamp for m in rec.msgs[keys.sim_truth(h)]]
        assert len(stamps) >= 15  # ~2 s minus the scene's start-up (compiling scripts) on a busy CPU
        assert (len(stamps) - 1) / (stamps[-1] - stamps[0]) > 23.0
    assert not any(k.endswith("/frame") for k in rec.msgs)


def test_files_backend_publishes_frames_without_truth(router_endpoint, client_factory, tmp_path: Path) -> None:
    clips = [tmp_path / "l.avi", tmp_path / "r.avi"]
    write_clip(clips[0], 60)
    write_clip(clips[1], 70)
    calib = tmp_path / "stereo.yaml"
    save_calibration(calib, sim_rig(["left", "right"], width=320, height=240))
    server, client = client_factory(), client_factory()
    rec = Recorder(client)
    time.sleep(0.3)
    s = CameraSettings(backend="files", files=[str(p) for p in clips], calibration_file=str(calib))
    ctx = _run_in_thread(s, router_endpoint, server, 1.2)
    got = get_calibration(client, 0.1)  # queryable is gone after the stop
    assert got is None
    left, right = rec.msgs[keys.camera_frame("left")], rec.msgs[keys.camera_frame("right")]
    assert len(left) >= 15 and len(right) >= 15
    assert not any("/sim/" in k for k in rec.msgs)
    assert {f.source for f in left} == {"file"} and (left[0].width, left[0].height) == (320, 240)
    assert ctx.counters.get("published.frame") >= 30


def test_slow_rendering_drops_images_not_truth(router_endpoint, client_factory, monkeypatch) -> None:
    """Renders taking 1.5 periods: frames thin out (dropped, counted), the truth keeps 25 Hz."""
    from services.camera.backends import SimBackend

    real = SimBackend.render

    def slow(self, tick):  # type: ignore[no-untyped-def]
        time.sleep(0.06)
        return real(self, tick)

    monkeypatch.setattr(SimBackend, "render", slow)
    server, client = client_factory(), client_factory()
    rec = Recorder(client)
    ctx = _run_in_thread(CameraSettings(), router_endpoint, server, 3.0)
    stamps = np.array([m.stamp for m in rec.msgs[keys.sim_truth("h0")]])
    assert len(stamps) > 20
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert rate > 23.0  # rendering inline would give 1 / 0.06 s = 16.7 Hz at best
    assert ctx.counters.get("frames_dropped") > 5
    assert 0 < ctx.counters.get("published.frame") < 2 * ctx.counters.get("published.truth")
