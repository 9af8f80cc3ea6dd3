"""Codec round trips and rejection of bad payloads (every reason maps onto one WireError)."""
from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from shared.codec import _to_wire, decode, decode_array, encode, encode_array
from shared.errors import WireError
from shared.messages import MotionPrediction, Occupancy, Pose3D, Roster, ShieldCommand, ShieldStatus
from shared.body import PART_JOINTS, PART_NAMES


def pose(**kw):
    base = dict(seq=1, stamp=time.time(), human="h0", joints=np.random.default_rng(0).normal(size=(13, 3)),
                covs=np.tile(np.eye(3) * 1e-4, (13, 1, 1)), ood=False, source="simulated")
    base.update(kw)
    return Pose3D(**base)


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "|u1", "<i4", "<i8", "|b1"])
def test_array_round_trip(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    b = decode_array(encode_array(a))
    assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)


def test_big_endian_is_sent_little_endian():
    a = np.arange(5, dtype=">f8")
    m = encode_array(a)
    assert m["dtype"] == "<f8" and np.array_equal(decode_array(m), a)


def test_object_arrays_never_travel():
    with pytest.raises(WireError):
        encode_array(np.array([object()], dtype=object))
    with pytest.raises(WireError) as e:
        decode_array({"dtype": "|O", "shape": [1], "data": b"\x00" * 8})
    assert e.value.reason == "malformed"


def test_pose_round_trip_is_exact():
    p = pose()
    q = decode(Pose3D, encode(p))
    assert np.array_equal(p.joints, q.joints) and np.array_equal(p.covs, q.covs)
    assert q.seq == p.seq and q.stamp == p.stamp and q.v == 1


def _nested(depth):
    v = 0
    for _ in range(depth):
        v = [v]
    return v


def _drop(msg, field):
    d = _to_wire(msg)
    del d[field]
    return msgpack.packb(d, use_bin_type=True)


def _tamper(msg, **fields):
    d = _to_wire(msg)
    d.update(fields)
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    "payload_fn,reason",
    [
        (lambda: b"\xc1garbage", "malformed"),
        (lambda: msgpack.packb([1, 2, 3]), "malformed"),
        (lambda: _tamper(pose(), v=2), "version"),
        (lambda: _tamper(pose(), joints=encode_array(np.zeros((12, 3)))), "shape"),
        (lambda: _tamper(pose(), joints=encode_array(np.full((13, 3), np.nan))), "nonfinite"),
        (lambda: _tamper(pose(), covs=encode_array(np.tile(-np.eye(3), (13, 1, 1)))), "not_psd"),
        (lambda: _tamper(pose(), covs=encode_array(np.tile(np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]]), (13, 1, 1)))), "not_psd"),
        (lambda: _tamper(pose(), stamp=time.time() + 60), "stamp"),
        (lambda: _tamper(pose(), stamp=12.0), "stamp"),
        (lambda: _tamper(pose(), stamp=float("nan")), "nonfinite"),
        (lambda: _tamper(pose(), extra_field=1), "schema"),
        (lambda: _tamper(pose(), joints={"dtype": "<f8", "shape": [13, 3], "data": b"123"}), "malformed"),
        # hostile array maps: each once escaped decode() as TypeError / ValueError / RecursionError
        (lambda: _tamper(pose(), joints={"dtype": ["<f8"], "shape": [13, 3], "data": b""}), "malformed"),
        (lambda: _tamper(pose(), joints={"dtype": "<f8", "shape": [2**62, 4], "data": b""}), "malformed"),
        (lambda: _tamper(pose(), joints={"dtype": "<f8", "shape": [2**32, 2**32], "data": b""}), "malformed"),
        (lambda: _tamper(pose(), joints={"dtype": "<f8", "shape": [1] * 70, "data": b"\0" * 8}), "malformed"),
        (lambda: _tamper(pose(), source=_nested(990)), "malformed"),
        # off the wire nothing is coerced: mistyped scalars and arrays are schema errors, not True/1/floats
        (lambda: _tamper(pose(), seq=True), "schema"),
        (lambda: _tamper(pose(), stamp=str(time.time())), "schema"),
        (lambda: _tamper(pose(), ood="no"), "schema"),
        (lambda: _tamper(pose(), ood=0), "schema"),
        (lambda: _tamper(pose(), joints=[["1", "2", "3"]] * 13), "schema"),
        (lambda: _tamper(pose(), joints=encode_array(np.ones((13, 3), bool))), "schema"),
        # a field the encoder always writes is required, however the model defaults it
        (lambda: _drop(pose(), "v"), "version"),
        (lambda: _drop(pose(), "ood_reason"), "schema"),
        (lambda: _drop(pose(), "frame_id"), "schema"),
    ],
)
def test_bad_payloads_raise_one_typed_error(payload_fn, reason):
    with pytest.raises(WireError) as e:
        decode(Pose3D, payload_fn())
    assert e.value.reason == reason


def test_missing_person_pose_needs_ood():
    assert decode(Pose3D, encode(pose(joints=None, covs=None, ood=True))).joints is None
    with pytest.raises(WireError):
        decode(Pose3D, _tamper(pose(), joints=None, covs=None))


def occupancy(**kw):
    s, j, p = 11, 13, len(PART_NAMES)
    base = dict(seq=0, stamp=time.time(), human="h0", mode="iso13855", model_id="cv", v_max=1.6,
                t_offsets=np.arange(s) * 0.04, centers=np.zeros((s, j, 3)), radii=np.full((s, j), 0.1),
                valid=np.ones(s, bool), parts=PART_NAMES, part_joints=PART_JOINTS, part_radii=np.full((s, p), 0.2))
    base.update(kw)
    return Occupancy(**base)


def test_occupancy_capsules_must_hold_every_joint_ball():
    """A shield may check the part capsules alone: a message with no parts, a joint no part covers, or a
    part thinner than its joints' balls would hide a person (or part of one) from it."""
    ok = occupancy()
    assert decode(Occupancy, encode(ok)).parts == PART_NAMES
    no_wrist = [i for i, (a, b) in enumerate(PART_JOINTS.tolist()) if 6 not in (a, b)]  # r_wrist: index 6
    thin = np.full((11, len(PART_NAMES)), 0.2)
    thin[3, 0] = 0.05  # below the 0.1 m joint balls
    for bad in (dict(parts=[], part_joints=encode_array(np.zeros((0, 2), np.int64)),
                     part_radii=encode_array(np.zeros((11, 0)))),
                dict(parts=[PART_NAMES[i] for i in no_wrist], part_joints=encode_array(PART_JOINTS[no_wrist]),
                     part_radii=encode_array(np.full((11, len(no_wrist)), 0.2))),
                dict(part_radii=encode_array(thin))):
        with pytest.raises(WireError) as err:
            decode(Occupancy, _tamper(ok, **bad))
        assert err.value.reason == "schema", bad


@pytest.mark.parametrize("field, shape", [("centers", (11, 13, 3)), ("radii", (11, 13))])
def test_no_coordinate_or_radius_beyond_any_cell(field, shape):
    """A finite 1e200 squares to inf in a distance and then to NaN, which passes no '<=' check."""
    a = np.zeros(shape) if field == "centers" else np.full(shape, 0.1)
    a.flat[5] = 1e200
    with pytest.raises(WireError) as err:
        decode(Occupancy, _tamper(occupancy(), **{field: encode_array(a)}))
    assert err.value.reason == "schema"
    with pytest.raises(WireError):
        decode(Pose3D, _tamper(pose(), joints=encode_array(np.full((13, 3), 2e4))))


def test_occupancy_round_trip_and_checks():
    o = occupancy()
    q = decode(Occupancy, encode(o))
    assert q.valid.dtype == bool and q.part_joints.dtype == np.int64 and np.array_equal(q.radii, o.radii)
    for bad, reason in [
        (dict(t_offsets=encode_array(np.arange(11)[::-1] * 0.04)), "schema"),
        (dict(radii=encode_array(np.full((11, 13), -0.1))), "schema"),
        (dict(radii=encode_array(np.full((10, 13), 0.1))), "shape"),
        (dict(mode="guess"), "schema"),
    ]:
        with pytest.raises(WireError) as e:
            decode(Occupancy, _tamper(o, **bad))
        assert e.value.reason == reason


def test_prediction_shapes_consistent():
    kp = 10
    m = MotionPrediction(seq=0, stamp=time.time(), human="h0", dt=0.04, means=np.zeros((kp, 13, 3)),
                         covs=np.tile(np.eye(3), (kp, 13, 1, 1)), valid=np.ones(kp, bool), accepted=True,
                         pose_valid=True, motion_ood=False, predictor="cv")
    decode(MotionPrediction, encode(m))
    with pytest.raises(WireError) as e:
        decode(MotionPrediction, _tamper(m, valid=encode_array(np.ones(9, bool))))
    assert e.value.reason == "shape"


def test_shield_command_state_consistency():
    c = ShieldCommand(seq=0, stamp=time.time(), robot="r0", state="STOP", speed_override=0.0, reason="stale",
                      valid_until=time.time() + 0.1, plan_t=np.zeros(0), plan_q=np.zeros((0, 7)))
    assert decode(ShieldCommand, encode(c)).state == "STOP"
    with pytest.raises(WireError):
        decode(ShieldCommand, _tamper(c, speed_override=0.5))


def test_no_float_field_takes_nan_or_infinity():
    """docs/wire.md: NaN/Inf are rejected, in scalar fields too (an inf valid_until or v_max would pass
    every comparison a consumer makes)."""
    cmd = ShieldCommand(seq=1, stamp=time.time(), robot="panda", state="STOP", speed_override=0.0, reason="x",
                        valid_until=time.time() + 0.1, plan_t=np.zeros(0), plan_q=np.zeros((0, 7)))
    cases = [(Occupancy, _tamper(occupancy(), v_max=float("inf"))),
             (ShieldCommand, _tamper(cmd, valid_until=float("inf"))),
             (ShieldCommand, _tamper(cmd, speed_override=float("nan"))),
             (Pose3D, _tamper(pose(joints=None, covs=None, ood=True), ood_score=float("nan")))]
    for cls, payload in cases:
        with pytest.raises(WireError) as e:
            decode(cls, payload)
        assert e.value.reason == "nonfinite", (cls.__name__, e.value)
    assert decode(ShieldCommand, encode(cmd)).valid_until == cmd.valid_until


def test_numbers_still_arrive_as_numbers():
    """Strict wire types refuse what a producer did not mean, not plain numbers: ints in float fields and
    integer or list arrays in float arrays are what other clients send."""
    q = decode(Pose3D, _tamper(pose(), stamp=int(time.time()), joints=[[1, 2, 3.5]] * 13))
    assert q.joints.dtype == np.float64 and q.joints[0].tolist() == [1.0, 2.0, 3.5]
    q = decode(Pose3D, _tamper(pose(), joints=encode_array(np.ones((13, 3), np.uint8))))
    assert q.joints.dtype == np.float64 and q.joints.sum() == 39


def test_only_declared_optional_fields_may_be_left_out():
    r = Roster(seq=3, stamp=time.time(), humans=[], unaccounted=0, source="yolo", blind_views={"cam0": "frozen"})
    assert decode(Roster, _drop(r, "blind_views")).blind_views == {}  # a pose2d from before the view checks
    with pytest.raises(WireError) as err:
        decode(Roster, _drop(r, "unaccounted"))
    assert err.value.reason == "schema"
    # Python callers still get the defaults: only the wire asks for every field
    assert Pose3D(seq=1, stamp=time.time(), human="h0", ood=True, source="simulated").ood_reason == ""


def test_shield_status_geometry_is_finite_and_radii_non_negative():
    st = ShieldStatus(seq=0, stamp=time.time(), robot="panda", state="STOP", reason="x", data_age_s=None,
                      min_separation_m=None, link_a=np.zeros((1, 3)), link_b=np.zeros((1, 3)),
                      link_r=np.full(1, 0.1), cycle_ms_p50=1.0, cycle_ms_p99=1.0, counters={})
    assert decode(ShieldStatus, encode(st)).link_r.tolist() == [0.1]
    for bad, reason in ((dict(link_a=encode_array(np.full((1, 3), np.inf))), "nonfinite"),
                        (dict(link_b=encode_array(np.full((1, 3), np.nan))), "nonfinite"),
                        (dict(link_r=encode_array(np.full(1, -0.1))), "schema")):
        with pytest.raises(WireError) as err:
            decode(ShieldStatus, _tamper(st, **bad))
        assert err.value.reason == reason, bad


def test_roster_round_trip_and_checks():
    r = Roster(seq=3, stamp=time.time(), humans=["h0", "h1.a"], unaccounted=2, source="yolo")
    assert decode(Roster, encode(r)) == r
    raw = msgpack.unpackb(encode(r), raw=False)
    for bad, reason in ((dict(humans=["h0", "h0"]), "schema"), (dict(humans=["a/b"]), "schema"),
                        (dict(humans=["*"]), "schema"), (dict(unaccounted=-1), "schema"),
                        (dict(humans="h0"), "schema")):
        with pytest.raises(WireError) as err:
            decode(Roster, msgpack.packb({**raw, **bad}))
        assert err.value.reason == reason, bad
