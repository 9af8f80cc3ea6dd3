"""The motion service as a real process on a real Zenoh router (loopback), tested over the wire.

Feeds Pose3D at 25 Hz, checks occupancy arrives at >= 24 Hz and decodes, then sends malformed
msgpack, wrong-shaped, NaN and stale pose3d payloads: the service survives, counts each by reason
(its counters line at exit), and runs the OOD branch for those ticks (pose_valid False, sets that
grow from the last valid pose, then turn invalid); valid input afterwards resumes by itself."""
from __future__ import annotations

import ast
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from shared import keys
from shared.codec import decode, encode, encode_array
from shared.messages import MotionPrediction, Occupancy, Pose3D

ROOT = Path(__file__).resolve().parents[2]
RATE = 25.0
HUMAN = "h1"
MAX_ANCHOR_AGE = 0.4


def valid_pose(seq: int, t: float) -> Pose3D:
    base = np.linspace([0.0, 1.5, 0.1], [0.3, 1.8, 1.7], 13)
    joints = base + np.array([0.5, -0.2, 0.0]) * (seq / RATE)  # walking at ~0.54 m/s
    return Pose3D(seq=seq, stamp=t, human=HUMAN, joints=joints, covs=np.tile(1e-4 * np.eye(3), (13, 1, 1)),
                  ood=False, source="test")


def raw(msg: Pose3D, **override) -> bytes:
    """The wire map of ``msg`` with fields replaced (bypasses our own validation on purpose)."""
    d = msgpack.unpackb(encode(msg), raw=False)
    for k, v in override.items():
        d[k] = encode_array(v) if isinstance(v, np.ndarray) else v
    return msgpack.packb(d, use_bin_type=True)


def bad_payloads(seq: int, t: float) -> list[tuple[str, bytes]]:
    good = valid_pose(seq, t)
    nan = good.joints.copy()
    nan[3, 1] = np.nan
    return [
        ("malformed", b"\xc1\x00not msgpack"),
        ("shape", raw(good, joints=np.zeros((12, 3)), covs=np.zeros((12, 3, 3)))),
        ("nonfinite", raw(good, joints=nan)),
        ("stale", raw(good, stamp=t - 1.0)),
    ]


def test_motion_service_over_the_wire(router_endpoint, client_factory):
    sess = client_factory()
    occ: list[tuple[float, Occupancy]] = []
    pred: list[tuple[float, MotionPrediction]] = []
    lock = threading.Lock()

    def on_occ(sample):
        with lock:
            occ.append((time.monotonic(), decode(Occupancy, sample.payload.to_bytes())))

    def on_pred(sample):
        with lock:
            pred.append((time.monotonic(), decode(MotionPrediction, sample.payload.to_bytes())))

    subs = [sess.declare_subscriber(keys.occupancy(HUMAN), on_occ),
            sess.declare_subscriber(keys.prediction(HUMAN), on_pred)]
    pub = sess.declare_publisher(keys.pose3d(HUMAN))
    env = dict(os.environ, PYTHONPATH=str(ROOT), HRC_LOG_LEVEL="INFO")
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.motion", "--zenoh-connect", router_endpoint,
         "--predictor", "constant_velocity", "--mode", "iso13855", "--slu", "",
         "--max-anchor-age-s", str(MAX_ANCHOR_AGE), "--stats-every-s", "2"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seq = 0
    next_t = time.monotonic()

    def wait_period() -> float:
        nonlocal next_t
        next_t += 1.0 / RATE
        time.sleep(max(0.0, next_t - time.monotonic()))
        return time.time()

    try:
        # phase A: valid poses until the first occupancy, then 3 s more (fills K_I = 50)
        t_first = None
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            pub.put(encode(valid_pose(seq, wait_period())))
            seq += 1
            with lock:
                if t_first is None and occ:
                    t_first = time.monotonic()
            if t_first is not None and time.monotonic() - t_first > 3.0:
                break
        assert t_first is not None, "no occupancy from the motion service"
        t_a_end = time.monotonic()
        # phase B: 1 s of bad payloads only, one per period, every kind
        sent: dict[str, int] = {}
        t_b_start = time.monotonic()
        for i in range(25):
            reason, payload = bad_payloads(seq, wait_period())[i % 4]
            pub.put(payload)
            sent[reason] = sent.get(reason, 0) + 1
            seq += 1
        t_b_end = time.monotonic()
        # phase C: valid poses again
        for _ in range(20):
            pub.put(encode(valid_pose(seq, wait_period())))
            seq += 1
        t_c_end = time.monotonic()
        time.sleep(0.2)
        assert proc.poll() is None, "motion service died"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        for s in subs:
            s.undeclare()

    assert proc.returncode == 0, out[-3000:]
    with lock:
        occ_l, pred_l = list(occ), list(pred)

    # rate and content in phase A (the last 2 s: buffer full, predictions accepted)
    win = [m for t, m in occ_l if t_a_end - 2.0 <= t <= t_a_end]
    span = win[-1].stamp - win[0].stamp
    assert (len(win) - 1) / span >= 24.0, (len(win), span)
    assert all(m.valid.all() and m.mode == "iso13855" and m.epsilon is None for m in win)
    # A pose arriving > 1.5 periods after the previous one is OOD by design (a watchdog tick, then
    # N_req ticks without acceptance); on this loaded 2-core machine processes get descheduled for
    # tens of ms now and then, so a few such ticks are expected. Ticks from real poses: ~25 Hz.
    assert sum(not m.ood for m in win) / span >= 22.0
    pa = [m for t, m in pred_l if t_a_end - 1.0 <= t <= t_a_end]
    assert sum(m.pose_valid and m.accepted and m.valid.all() for m in pa) >= 0.6 * len(pa) > 0

    # phase B: every bad payload is missing: watchdog ticks with the OOD branch, sets grow, then invalid
    pb = [m for t, m in pred_l if t_b_start + 0.1 <= t <= t_b_end]
    assert len(pb) >= 18 and not any(m.pose_valid for m in pb)
    ob = [m for t, m in occ_l if t_b_start + 0.1 <= t <= t_b_end]
    assert all(m.ood for m in ob)
    stamps = np.array([m.stamp for m in ob])
    assert (np.diff(stamps) > 0).all()
    grow = [m for m in ob if m.valid.all()]
    assert len(grow) >= 3 and all(np.all(b.radii[0] > a.radii[0]) for a, b in zip(grow, grow[1:]))
    assert any(not m.valid.any() for m in ob), "sets never turned invalid while input was missing"

    # phase C: resumed by itself (N_req = 3 valid poses, then predictions are accepted again)
    pc = [m for t, m in pred_l if t_b_end + 0.3 <= t <= t_c_end]
    oc = [m for t, m in occ_l if t_b_end + 0.3 <= t <= t_c_end]
    assert pc and sum(m.pose_valid for m in pc) >= 0.6 * len(pc) and any(m.accepted for m in pc)
    assert oc and all(m.valid.all() for m in oc)

    # the service's own counters (logged at exit) count every rejection by reason
    line = next(ln for ln in out.splitlines() if " counters {" in ln)
    counters = ast.literal_eval(line.split(" counters ", 1)[1])
    for reason, n in sent.items():
        assert counters.get(f"rejected.{reason}", 0) >= n, (reason, counters)
    assert counters["ticks.watchdog"] >= 20
    assert "latency_ms rx->occupancy" in out


def test_configured_human_without_input_gets_invalid_sets_at_the_rate(router_endpoint, client_factory):
    """A configured person that never appears: the watchdog publishes every period, sets invalid, OOD."""
    sess = client_factory()
    occ: list[Occupancy] = []
    pred: list[MotionPrediction] = []
    subs = [sess.declare_subscriber(keys.occupancy("h2"), lambda s: occ.append(decode(Occupancy, s.payload.to_bytes()))),
            sess.declare_subscriber(keys.prediction("h2"),
                                    lambda s: pred.append(decode(MotionPrediction, s.payload.to_bytes())))]
    env = dict(os.environ, PYTHONPATH=str(ROOT), HRC_MOTION_HUMANS="h2")
    proc = subprocess.Popen([sys.executable, "-m", "services.motion", "--zenoh-connect", router_endpoint,
                             "--predictor", "constant_velocity", "--mode", "iso13855", "--slu", ""],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 15.0
        while not occ and time.monotonic() < deadline:
            time.sleep(0.02)
        n0, t0 = len(occ), time.monotonic()
        time.sleep(1.5)
        n1, t1 = len(occ), time.monotonic()
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
        for s in subs:
            s.undeclare()
    assert proc.returncode == 0, out[-2000:]
    assert (n1 - n0) / (t1 - t0) >= 22.0, (n1 - n0, t1 - t0)
    assert occ and all(not m.valid.any() and m.ood for m in occ)
    assert pred and all(not m.pose_valid and not m.valid.any() for m in pred)
    assert (np.diff([m.stamp for m in occ]) > 0).all()


def wrong_horizon(settings):
    """A predictor factory (by 'module:attr' name) whose K_P disagrees with the settings."""
    from services.motion.constant_velocity import ConstantVelocityPredictor

    return ConstantVelocityPredictor(settings.k_in, settings.k_pred + 1, settings.dt)


def window_five(settings):
    from services.motion.constant_velocity import ConstantVelocityPredictor

    return ConstantVelocityPredictor(settings.k_in, settings.k_pred, settings.dt, window=5)


def test_predictor_and_settings_are_checked_at_start():
    import pytest
    from pydantic import ValidationError

    from services.motion.config import MotionSettings
    from services.motion.service import make_predictor, make_slu

    defaults = MotionSettings()
    assert (defaults.predictor, defaults.mode, defaults.v_max) == ("learned", "conformal", 2.0)
    assert defaults.slu.endswith("slu_motion:slu_from_settings")
    assert make_predictor(MotionSettings(predictor="constant_velocity")).name == "constant_velocity"
    assert make_predictor(MotionSettings(predictor=f"{__name__}:window_five")).window == 5
    with pytest.raises(ValueError, match="k_pred"):
        make_predictor(MotionSettings(predictor=f"{__name__}:wrong_horizon"))
    assert make_slu(MotionSettings(slu="")) is None
    for bad in ({"n_req": 60}, {"mode": "conformal", "calibration_path": ""}, {"slu": "x:y"}, {"watchdog_periods": 1.0}, {"humans": ""}):
        with pytest.raises(ValidationError):
            MotionSettings(**bad)


def test_conformal_mode_in_process(router_endpoint, client_factory, tmp_path):
    """Hook (b) end to end over a real router: MotionService in conformal mode with a calibration
    artefact; steps 1..K_P are B(M mean, alpha sqrt(lambda_max(C))) with C from the published
    prediction of the same tick, and a shifted-out slot falls back to ISO 13855."""
    import logging

    import pytest

    conformal = pytest.importorskip("services.motion.conformal")
    from services.motion.config import MotionSettings
    from services.motion.service import MotionService
    from shared.service import ServiceContext
    from shared.zenoh_session import ZenohConfig

    alpha = np.linspace(1.5, 4.0, 10 * 13).reshape(10, 13)
    art = conformal.make_artefact(alpha, epsilon=0.01, calibrator="max_score", n_windows=500, n_sequences=5,
                                  dt_s=1 / RATE, data={"split": "test"}, protocol="unit-test",
                                  model_id="constant_velocity", model_sha256="0" * 64)
    path = conformal.save_calibration(art, tmp_path / "cal.json")
    settings = MotionSettings(k_in=10, predictor="constant_velocity", mode="conformal", slu="",
                              calibration_path=str(path), humans=["*"])
    service_sess, sess = client_factory(), client_factory()
    ctx = ServiceContext("motion", "test", settings, ZenohConfig(connect=[router_endpoint]), service_sess,
                         logging.getLogger("motion.test"), threading.Event())
    occ: dict[int, Occupancy] = {}
    pred: dict[int, MotionPrediction] = {}
    subs = [sess.declare_subscriber(keys.occupancy(HUMAN), lambda s: occ.setdefault(
                (m := decode(Occupancy, s.payload.to_bytes())).seq, m)),
            sess.declare_subscriber(keys.prediction(HUMAN), lambda s: pred.setdefault(
                (m := decode(MotionPrediction, s.payload.to_bytes())).seq, m))]
    service = MotionService(ctx)
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    pub = sess.declare_publisher(keys.pose3d(HUMAN))
    time.sleep(0.5)  # subscriptions reach the router
    try:
        for seq in range(40):
            pub.put(encode(valid_pose(seq, time.time())))
            time.sleep(1 / RATE)
        time.sleep(0.15)  # silence: watchdog ticks shift M
    finally:
        ctx.stop.set()
        thread.join(5)
        for s in subs:
            s.undeclare()
    assert not thread.is_alive()
    ok = [s for s, m in pred.items() if m.accepted and s in occ]
    assert len(ok) >= 10
    for s in ok:
        o, p = occ[s], pred[s]
        assert o.mode == "conformal" and o.epsilon == 0.01 and o.calibration_id == art.id
        assert o.model_id == "constant_velocity" and o.valid.all() and not o.fallback
        assert np.allclose(o.centers[1:], p.means)
        assert np.allclose(o.radii[1:], alpha * np.sqrt(np.linalg.eigvalsh(p.covs)[..., -1]))
    shifted = [s for s, m in pred.items() if not m.pose_valid and m.valid[:-1].all() and not m.valid[-1]]
    assert shifted, "no watchdog tick with a shifted motion buffer"
    o, p = occ[shifted[0]], pred[shifted[0]]
    assert o.fallback and o.ood and o.valid.all()
    # a shifted slot k holds the prediction made one tick ago for horizon k + 1: it keeps alpha[k + 1]
    assert np.allclose(o.radii[1:-1], alpha[1:] * np.sqrt(np.linalg.eigvalsh(p.covs[:-1])[..., -1]))
    assert np.allclose(o.radii[-1], o.radii[0] + 10 / RATE * o.v_max)  # ISO step K from the anchor


def alternating_slu(settings):
    """A stand-in SLU_mot scorer (factory for ``--slu``): every second window scores above tau_mot = 1."""
    calls = iter(range(10**9))
    return lambda poses, covs: 2.0 * (next(calls) % 2)


@contextlib.contextmanager
def in_process_service(router_endpoint, client_factory, settings, out_key: str, out_cls):
    """A MotionService running in a thread on the test router; yields (pose3d publisher, messages of
    ``out_cls`` on ``out_key`` by seq, service). Stops it and checks the thread ended."""
    import logging

    from services.motion.service import MotionService
    from shared.service import ServiceContext
    from shared.zenoh_session import ZenohConfig

    ctx = ServiceContext("motion", "test", settings, ZenohConfig(connect=[router_endpoint]), client_factory(),
                         logging.getLogger("motion.test"), threading.Event())
    sess = client_factory()
    got: dict = {}
    sub = sess.declare_subscriber(out_key, lambda s: got.setdefault(
        (m := decode(out_cls, s.payload.to_bytes())).seq, m))
    service = MotionService(ctx)
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    pub = sess.declare_publisher(keys.pose3d(HUMAN))
    time.sleep(0.5)  # subscriptions reach the router
    try:
        yield pub, got, service
    finally:
        ctx.stop.set()
        thread.join(5)
        sub.undeclare()
    assert not thread.is_alive()


def test_motion_ood_ticks_are_counted(router_endpoint, client_factory):
    """``ticks.motion_ood`` counts the ticks whose SLU_mot score exceeded tau_mot (the live false-alarm
    rate on in-distribution input), and agrees with the motion_ood flags on the wire."""
    from services.motion.config import MotionSettings

    settings = MotionSettings(k_in=10, predictor="constant_velocity", mode="iso13855",
                              slu=f"{__name__}:alternating_slu", tau_mot=1.0, humans=["*"])
    with in_process_service(router_endpoint, client_factory, settings, keys.prediction(HUMAN),
                            MotionPrediction) as (pub, pred, service):
        for seq in range(30):
            pub.put(encode(valid_pose(seq, time.time())))
            time.sleep(1 / RATE)
        time.sleep(0.1)
    counted = service.counters.get("ticks.motion_ood")
    flagged = sum(m.motion_ood for m in pred.values())
    predicted = service.counters.get("ticks.accepted") + service.counters.get("ticks.shifted")
    assert flagged >= 8 and flagged <= counted <= predicted
    assert abs(counted - predicted / 2) <= 1  # every second scored window


def _run_conformal_service(router_endpoint, client_factory, tmp_path, alpha_value: float, n_frames: int):
    """MotionService in process (constant velocity, conformal sets with a flat alpha, aci window 40) fed a
    person walking with 1 cm of per-frame jitter; returns (occupancy by seq, counters)."""
    from services.motion import conformal
    from services.motion.config import MotionSettings

    art = conformal.make_artefact(np.full((10, 13), alpha_value), epsilon=0.01, calibrator="max_score",
                                  n_windows=500, n_sequences=5, dt_s=1 / RATE, data={"split": "test"},
                                  protocol="unit-test", model_id="constant_velocity", model_sha256="0" * 64)
    path = conformal.save_calibration(art, tmp_path / f"cal_{alpha_value}.json")
    settings = MotionSettings(k_in=10, predictor="constant_velocity", mode="conformal", slu="",
                              calibration_path=str(path), humans=["*"], aci_window=40)
    rng = np.random.default_rng(0)
    with in_process_service(router_endpoint, client_factory, settings, keys.occupancy(HUMAN),
                            Occupancy) as (pub, occ, service):
        t0 = time.time()
        for seq in range(n_frames):  # capture stamps on the 25 Hz grid, as a camera's
            msg = valid_pose(seq, t0 + seq / RATE)
            pub.put(encode(msg.model_copy(update={"joints": msg.joints + rng.normal(0.0, 0.01, (13, 3))})))
            time.sleep(max(t0 + (seq + 1) / RATE - time.time(), 0.0))
    return occ, service.counters.snapshot()


def test_sets_that_miss_the_measured_poses_raise_aci_drift(router_endpoint, client_factory, tmp_path):
    """The online monitor runs in the service: sets far too small for the input (alpha 0.05) miss the
    poses measured later, so after its minimum window the occupancy carries 'aci_drift' (the sets
    themselves unchanged); sets that cover (alpha 20) never raise it."""
    occ, counters = _run_conformal_service(router_endpoint, client_factory, tmp_path, 0.05, 90)
    flagged = [s for s, o in sorted(occ.items()) if keys.ACI_DRIFT in o.flags]
    assert flagged and counters.get("aci.drift_raised") == 1, counters
    first = flagged[0]
    assert first > 30  # needs >= 20 completed predictions (each completes 10 ticks after it was made)
    assert all(keys.ACI_DRIFT in occ[s].flags for s in occ if s > first)  # no clearing while it keeps missing
    assert occ[first].mode == "conformal" and not occ[first].fallback
    occ, counters = _run_conformal_service(router_endpoint, client_factory, tmp_path, 20.0, 90)
    # (an input_missing flag from a late pose on a loaded machine is another matter: only the drift flag counts)
    assert len(occ) > 60 and not any(keys.ACI_DRIFT in o.flags for o in occ.values())
    assert "aci.drift_raised" not in counters


def test_motion_is_alive_only_once_set_up(router_endpoint, client_factory):
    """The liveliness token (what the shield waits for, and the fault bench's "back") is declared when the
    service is ready to tick, not when its process reached the router."""
    import logging

    from services.motion.config import MotionSettings
    from services.motion.service import MotionService
    from shared.liveliness import AliveWatcher
    from shared.service import ServiceContext
    from shared.zenoh_session import ZenohConfig

    watcher = AliveWatcher(client_factory())
    settings = MotionSettings(k_in=10, predictor="constant_velocity", mode="iso13855", slu="", humans=["*"])
    ctx = ServiceContext("motion", "ready-test", settings, ZenohConfig(connect=[router_endpoint]), client_factory(),
                         logging.getLogger("motion.test"), threading.Event())
    service = MotionService(ctx)
    time.sleep(0.5)
    assert not watcher.service_alive("motion")  # connected, but not ticking yet
    thread = threading.Thread(target=service.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 5.0
        while not watcher.service_alive("motion") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert watcher.service_alive("motion")
        token = ctx.token
        ctx.ready()  # idempotent
        assert ctx.token is token
    finally:
        ctx.stop.set()
        thread.join(5)
