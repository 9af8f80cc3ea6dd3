"""The viewer end to end: real router, the viewer service as a process, a Foxglove WebSocket client;
and a raw MCAP recording read back, then replayed into a viewer."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from services.viewer.replay import replay_to_viewer
from services.viewer.viewer import TOPIC_OCCUPANCY, Viewer
from shared import keys
from shared.codec import decode, encode
from shared.messages import Occupancy, ShieldStatus
from tests.conftest import ROOT, free_port
from tests.viewer import samples
from tests.viewer.foxglove_decode import decode as pb_decode
from tests.viewer.ws_client import FoxgloveClient


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "services.viewer", *args], cwd=ROOT, env=env,
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def _stop(p: subprocess.Popen[bytes]) -> int:
    p.send_signal(signal.SIGTERM)
    try:
        return p.wait(15)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait()


class Publisher:
    """The pipeline's messages at 25 Hz from a real client session, plus the calibration queryable."""

    def __init__(self, session: zenoh.Session) -> None:
        self.s = session
        cal = encode(samples.calibration())
        self.q = session.declare_queryable(keys.CALIBRATION, lambda q: q.reply(keys.CALIBRATION, cal))
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.wait(0.04):
            self.s.put(keys.camera_frame("cam0"), encode(samples.frame("cam0", seq)))
            self.s.put(keys.pose3d("h0"), encode(samples.pose(seq)))
            self.s.put(keys.occupancy("h0"), encode(samples.occupancy(seq)))
            self.s.put(keys.shield_status("panda"), encode(samples.status("SLOW", seq)))
            self.s.put(keys.shield_command("panda"), encode(samples.command("SLOW", seq)))
            self.s.put(keys.occupancy("h9"), b"\x93garbage")  # invalid: must never be drawn
            seq += 1

    def close(self) -> None:
        self.stop.set()
        self.t.join(2)
        self.q.undeclare()


@pytest.fixture
def publisher(client_factory) -> Iterator[Publisher]:
    p = Publisher(client_factory())
    yield p
    p.close()


def test_live_viewer_serves_the_scene(router_endpoint: str, publisher: Publisher, tmp_path: Path) -> None:
    port = free_port()
    scene_mcap = tmp_path / "scene.mcap"
    proc = _spawn(["--zenoh-connect", router_endpoint, "--port", str(port), "--scene-mcap", str(scene_mcap)],
                  tmp_path / "viewer.log")
    client = None
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout_s=30)
        want = ["/scene/occupancy", "/scene/skeletons", "/scene/robot", "/shield/status", "/shield/command",
                "/camera/cam0/image", "/camera/cam0/keypoints"]
        ok = client.wait(lambda: all(client.got(t) for t in want), 30)
        assert ok, f"missing {[t for t in want if not client.got(t)]}; log: {(tmp_path / 'viewer.log').read_text()[-2000:]}"
        occ = client.got("/scene/occupancy")[-1].entities
        ids = {e.id for e in occ}
        assert ids == {"occupancy/h0/spheres", "occupancy/h0/capsules"}  # the garbage on h9 never shows
        spheres = next(e for e in occ if e.id.endswith("spheres")).spheres
        assert len(spheres) == (samples.STEPS + 1) * 13
        assert all(e.entities[0].id == "skeleton/h0" and len(e.entities[0].spheres) == 13
                   for e in client.got("/scene/skeletons"))
        robot = client.got("/scene/robot")[-1].entities[0]
        assert robot.texts[0].text.startswith("SLOW") and len(robot.cylinders) == 2
        st = client.got("/shield/status")[-1]
        assert st["state"] == "SLOW" and st["state_level"] == 1 and st["min_separation_m"] == pytest.approx(0.3)
        assert client.got("/shield/command")[-1]["state"] == "SLOW"
        img = client.got("/camera/cam0/image")[-1]
        assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8" and img.frame_id == "cam0"
        kp = client.got("/camera/cam0/keypoints")[-1]
        assert len(kp.points[0].points) == 13
    finally:
        if client is not None:
            client.close()
        rc = _stop(proc)
    assert rc == 0
    log = (tmp_path / "viewer.log").read_text()
    assert "rejected" in log  # the garbage was refused with a log line (and a counter)
    # the scene MCAP is complete and decodable with its embedded schemas
    with open(scene_mcap, "rb") as f:
        topics: dict[str, int] = {}
        last = None
        for schema, channel, message in make_reader(f).iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if channel.topic == "/scene/occupancy":
                last = pb_decode(schema.name, schema.data, message.data)
    assert topics.get("/scene/occupancy", 0) >= 1 and topics.get("/camera/cam0/image", 0) >= 1, topics
    assert last is not None and last.entities[0].id.startswith("occupancy/h0/")


def test_record_read_back_and_replay(router_endpoint: str, client_factory, tmp_path: Path) -> None:
    out = tmp_path / "wire.mcap"
    proc = _spawn(["record", "--zenoh-connect", router_endpoint, "--out", str(out)], tmp_path / "record.log")
    pub = client_factory()
    try:
        # The recorder is up once its liveliness token shows (declared once its subscriber is up: ctx.ready()).
        assert _wait(lambda: any(r.ok for r in pub.liveliness().get("hrc/alive/viewer/*", timeout=1.0)), 30)
        time.sleep(0.5)
        sent = [samples.occupancy(i) for i in range(30)]
        for i, occ in enumerate(sent):
            pub.put(keys.occupancy("h0"), encode(occ))
            pub.put(keys.shield_status("panda"), encode(samples.status("STOP" if i % 2 else "CONTINUE", i)))
            time.sleep(0.02)
        time.sleep(0.5)
    finally:
        rc = _stop(proc)
    assert rc == 0, (tmp_path / "record.log").read_text()[-2000:]
    got: dict[str, list] = {}
    with open(out, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            got.setdefault(channel.topic, []).append((schema.name, channel.message_encoding, message))
    occ = got[keys.occupancy("h0")]
    assert {(s, e) for s, e, _ in occ} == {("Occupancy", "msgpack")}
    back = [decode(Occupancy, m.data) for _, _, m in occ]
    assert [o.seq for o in back] == list(range(30))
    np.testing.assert_array_equal(back[7].radii, sent[7].radii)
    assert [decode(ShieldStatus, m.data).state for _, _, m in got[keys.shield_status("panda")]][:2] == ["CONTINUE", "STOP"]
    assert occ[0][2].publish_time == int(sent[0].stamp * 1e9)

    viewer = Viewer(port=free_port())
    client = FoxgloveClient(f"ws://127.0.0.1:{viewer.port}")
    try:
        assert client.wait(lambda: TOPIC_OCCUPANCY in client.topics() and client._sub_to_channel, 10)
        time.sleep(0.3)  # the subscription reaches the server
        shown = replay_to_viewer(str(out), viewer, speed=0.0, stop=threading.Event())
        assert shown == 60
        assert client.wait(lambda: len(client.got(TOPIC_OCCUPANCY)) == 30, 10), len(client.got(TOPIC_OCCUPANCY))
        robot = [m.entities[0].texts[0].text.split()[0] for m in client.got("/scene/robot")]
        assert robot[:4] == ["CONTINUE", "STOP", "CONTINUE", "STOP"]
    finally:
        client.close()
        viewer.close()


def _wait(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return False


def test_recorder_keeps_only_its_key_expression(client_factory, tmp_path: Path) -> None:
    """``--record-keys hrc/pose/**``: a tau_mot calibration session without the camera frames."""
    from services.viewer.recording import WireRecorder, read

    rec = WireRecorder(client_factory(), tmp_path / "poses.mcap", "hrc/pose/**")
    pub = client_factory()
    time.sleep(0.5)  # the subscription reaches the router
    for i in range(5):
        pub.put(keys.pose3d("h0"), bytes([i]))
        pub.put(keys.occupancy("h0"), encode(samples.occupancy(i)))
        time.sleep(0.02)
    time.sleep(0.5)
    rec.close()
    got = list(read(tmp_path / "poses.mcap"))
    assert [r.key for r in got] == [keys.pose3d("h0")] * 5
    assert [r.payload for r in got] == [bytes([i]) for i in range(5)]
