"""Access control of the deployment's router config (deploy/zenoh/router.json5) on a real router.

The router is ``python -m shared.router --config-file`` in its own process on a free loopback port,
with a dictionary written by deploy/gen_credentials.py. Oracle: which identity published each payload
is written into the payload, so a subscriber can tell whose puts got through."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from deploy.gen_credentials import write_credentials
from shared import healthcheck, keys
from shared.zenoh_session import ZenohConfig, build_config
from tests.conftest import ROOT, free_port
from tests.deploy.compose_config import compose_config

ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "router.json5"
USERS = ["camera", "pose2d", "motion", "shield", "viewer", "observer"]


def _open(ep: str, user: str = "", password: str = "", timeout_ms: int = 3000) -> zenoh.Session:
    conf = build_config(ZenohConfig(connect=[ep], user=user, password=password))
    conf.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))  # refuse, do not retry forever
    return zenoh.open(conf)


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("acl")
    creds = write_credentials(tmp / "secrets", USERS)
    text = ROUTER_CONFIG.read_text()
    assert "/etc/zenoh/credentials.txt" in text
    cfg = tmp / "router.json5"
    cfg.write_text(text.replace("/etc/zenoh/credentials.txt", str(tmp / "secrets" / "credentials.txt")))
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "shared.router", "--listen", ep, "--config-file", str(cfg)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    sessions: dict[str, zenoh.Session] = {}
    try:
        deadline = time.monotonic() + 20
        while True:  # the router is up once an authorised client can open
            try:
                sessions["observer"] = _open(ep, "observer", creds["observer"], 500)
                break
            except zenoh.ZError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    out = proc.stdout.read().decode() if proc.stdout else ""
                    pytest.fail(f"router with {cfg} did not come up: {out[-2000:]}")
        for u in ("motion", "shield", "camera", "viewer", "pose2d"):
            sessions[u] = _open(ep, u, creds[u])
        yield ep, creds, sessions
    finally:
        for s in sessions.values():
            s.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Collector:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self, prefix: str) -> list[bytes]:
        with self.lock:
            return [p for k, p in self.items if k.startswith(prefix)]


def _put_rounds(puts: list[tuple[zenoh.Session, str, bytes]], n: int = 10) -> None:
    for i in range(n):
        for s, key, payload in puts:
            s.put(key, payload + b"#%d" % i)
        time.sleep(0.02)


def test_only_motion_puts_occupancy_and_only_shield_puts_commands(acl_router) -> None:
    _, _, s = acl_router
    col = Collector()
    subs = [s["observer"].declare_subscriber("hrc/occupancy/**", col),
            s["observer"].declare_subscriber("hrc/shield/**", col)]
    try:
        time.sleep(0.5)  # subscriber interest reaches the publishers
        occ, cmd = keys.occupancy("h0"), keys.shield_command("panda")
        _put_rounds([
            (s["motion"], occ, b"motion"), (s["camera"], occ, b"camera"), (s["viewer"], occ, b"viewer"),
            (s["shield"], cmd, b"shield"), (s["motion"], cmd, b"motion"), (s["viewer"], cmd, b"viewer"),
        ])
        time.sleep(0.5)
        got_occ, got_cmd = col.payloads("hrc/occupancy/"), col.payloads("hrc/shield/")
    finally:
        for sub in subs:
            sub.undeclare()
    # The authorised identities' puts all arrive (positive control: the subscriber does work), the
    # others' never (the subscriber is its own session: a session delivers its own puts locally).
    assert sorted(got_occ) == sorted(b"motion#%d" % i for i in range(10)), got_occ
    assert sorted(got_cmd) == sorted(b"shield#%d" % i for i in range(10)), got_cmd


def test_only_motion_puts_the_occupancy_roster_and_only_pose2d_the_pose_roster(acl_router) -> None:
    """An empty occupancy roster lets the shield run the robot, so nobody but motion may put one."""
    _, _, s = acl_router
    col = Collector()
    sub = s["observer"].declare_subscriber("hrc/roster/**", col)
    try:
        time.sleep(0.5)
        occ, pose = keys.OCCUPANCY_ROSTER, keys.pose_roster("p1")
        _put_rounds([
            (s["motion"], occ, b"motion"), (s["pose2d"], occ, b"pose2d"), (s["camera"], occ, b"camera"),
            (s["viewer"], occ, b"viewer"), (s["pose2d"], pose, b"pose2d-pose"), (s["camera"], pose, b"camera-pose"),
        ])
        time.sleep(0.5)
        got_occ, got_pose = col.payloads(occ), col.payloads(pose)
    finally:
        sub.undeclare()
    assert sorted(got_occ) == sorted(b"motion#%d" % i for i in range(10)), got_occ
    assert sorted(got_pose) == sorted(b"pose2d-pose#%d" % i for i in range(10)), got_pose


def test_service_puts_its_own_keys(acl_router) -> None:
    """The rest of the pipeline still works under default-deny: frames from camera, queries answered."""
    _, _, s = acl_router
    col = Collector()
    sub = s["observer"].declare_subscriber("hrc/camera/**", col)
    qbl = s["camera"].declare_queryable(keys.CALIBRATION, lambda q: q.reply(keys.CALIBRATION, b"calib"))
    try:
        time.sleep(0.5)
        _put_rounds([(s["camera"], keys.camera_frame("c0"), b"frame"), (s["motion"], keys.camera_frame("c0"), b"fake")], 3)
        replies = [r.ok.payload.to_bytes() for r in s["observer"].get(keys.CALIBRATION, timeout=2.0) if r.ok]
        time.sleep(0.3)
        assert sorted(col.payloads("hrc/camera/")) == [b"frame#0", b"frame#1", b"frame#2"]
        assert replies == [b"calib"]
    finally:
        sub.undeclare()
        qbl.undeclare()


def test_only_motion_declares_the_motion_liveliness_token(acl_router) -> None:
    """The shield STOPs when the motion token vanishes: nobody else may fake it."""
    _, _, s = acl_router
    real = s["motion"].liveliness().declare_token(keys.alive("motion", "real"))
    fake = s["camera"].liveliness().declare_token(keys.alive("motion", "fake"))
    own = s["camera"].liveliness().declare_token(keys.alive("camera", "c"))
    try:
        time.sleep(0.5)
        seen = sorted(str(r.ok.key_expr) for r in s["observer"].liveliness().get("hrc/alive/**", timeout=2.0) if r.ok)
        assert seen == [keys.alive("camera", "c"), keys.alive("motion", "real")]
    finally:
        for t in (real, fake, own):
            t.undeclare()


@pytest.mark.parametrize("who", ["wrong_password", "unknown_user", "anonymous"])
def test_unauthenticated_client_is_refused_at_open(acl_router, who: str) -> None:
    ep, creds, _ = acl_router
    user, pw = {"wrong_password": ("motion", creds["motion"] + "x"), "unknown_user": ("mallory", "pw"),
                "anonymous": ("", "")}[who]
    with pytest.raises(zenoh.ZError):
        _open(ep, user, pw, timeout_ms=1500).close()
    _open(ep, "motion", creds["motion"], timeout_ms=1500).close()  # control: the right password opens


def test_healthcheck_sees_its_own_token(acl_router, monkeypatch: pytest.MonkeyPatch) -> None:
    ep, creds, s = acl_router
    monkeypatch.setenv("HRC_ZENOH_CONNECT", ep)
    monkeypatch.setenv("HRC_ZENOH_USER", "motion")
    monkeypatch.setenv("HRC_ZENOH_PASSWORD", creds["motion"])
    monkeypatch.setenv("HRC_INSTANCE", "hc-test")
    assert not healthcheck.check("motion", 1.0)
    token = s["motion"].liveliness().declare_token(keys.alive("motion", "hc-test"))
    try:
        time.sleep(0.3)
        assert healthcheck.check("motion", 1.0)
        monkeypatch.setenv("HRC_ZENOH_PASSWORD", "wrong")
        assert not healthcheck.check("motion", 1.0)
    finally:
        token.undeclare()


def test_router_config_loads_in_python_zenoh() -> None:
    conf = zenoh.Config.from_file(str(ROUTER_CONFIG))
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(conf.get_json("transport/link/tx/queue/size/real_time")) == 16


def test_compose_validates_offline() -> None:
    for argv in ([str(ROOT / ".venv/bin/check-jsonschema"), "--builtin-schema", "vendor.compose-spec", "compose.yaml",
                  "deploy/compose.cameras.yaml"],
                 [str(ROOT / ".venv/bin/docker-compose"), "-f", "compose.yaml", "config", "--quiet"]):
        if not Path(argv[0]).exists():
            pytest.skip(f"{argv[0]} not installed (requirements-dev.txt)")
        out = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, f"{' '.join(argv)}: {out.stdout}{out.stderr}"


def test_compose_mounts_acl_and_gives_each_service_an_identity() -> None:
    services = compose_config()["services"]
    router = services["zenoh"]
    assert "/etc/zenoh/router.json5" in router["command"]
    targets = {v["target"]: v["source"] for v in router["volumes"]}
    assert Path(targets["/etc/zenoh/router.json5"]).resolve() == ROUTER_CONFIG.resolve()
    assert "/etc/zenoh/credentials.txt" in targets
    for name in ("camera", "pose2d", "motion", "shield"):
        svc = services[name]
        assert svc["environment"]["HRC_ZENOH_USER"] == name
        assert svc["healthcheck"]["test"][-1] == name


def _tls_conf(tls_dir: Path, mode: str, endpoint: str, key: Path, cert: Path) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    side = "listen" if mode == "router" else "connect"
    c.insert_json5(f"{side}/endpoints", json.dumps([endpoint]))
    if mode != "router":
        c.insert_json5("connect/timeout_ms", "3000")
    c.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate": str(tls_dir / "ca.pem"), "enable_mtls": True,
        f"{side}_private_key": str(key), f"{side}_certificate": str(cert)}))
    return c


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed: no TLS certificates")
def test_generated_tls_certificates_work_and_foreign_ones_are_refused(tmp_path: Path) -> None:
    from deploy.gen_credentials import write_tls

    assert write_tls(tmp_path, ["motion", "observer"], ["localhost", "127.0.0.1"])
    t = tmp_path / "tls"
    ep = f"tls/localhost:{free_port()}"
    router = zenoh.open(_tls_conf(t, "router", ep, t / "router.key", t / "router.pem"))
    opened: list[zenoh.Session] = []
    try:
        col = Collector()
        obs = zenoh.open(_tls_conf(t, "client", ep, t / "observer.key", t / "observer.pem"))
        opened.append(obs)
        sub = obs.declare_subscriber("hrc/**", col)
        pub = zenoh.open(_tls_conf(t, "client", ep, t / "motion.key", t / "motion.pem"))
        opened.append(pub)
        time.sleep(0.5)
        pub.put(keys.occupancy("h0"), b"over tls")
        assert _until(lambda: col.payloads("hrc/") == [b"over tls"], 3.0)
        sub.undeclare()
        # a certificate from another CA, even with the right common name, is refused at open
        subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                        "-nodes", "-keyout", str(tmp_path / "evil.key"), "-out", str(tmp_path / "evil.pem"),
                        "-days", "2", "-subj", "/CN=motion"], check=True, capture_output=True)
        with pytest.raises(zenoh.ZError):
            opened.append(zenoh.open(_tls_conf(t, "client", ep, tmp_path / "evil.key", tmp_path / "evil.pem")))
    finally:
        for s in opened:
            s.close()
        router.close()


def _until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())
