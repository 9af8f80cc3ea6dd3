"""Inbox over a real router: valid messages kept, bad ones counted by reason and dropped."""
from __future__ import annotations

import time

import numpy as np

from shared import keys
from shared.codec import _to_wire, encode, encode_array
from shared.inbox import Inbox
from shared.messages import Pose3D
from shared.metrics import Counters
from shared.zenoh_session import safety_publisher

import msgpack


def make_pose(seq, stamp=None):
    return Pose3D(seq=seq, stamp=time.time() if stamp is None else stamp, human="h0",
                  joints=np.zeros((13, 3)), covs=np.tile(np.eye(3) * 1e-4, (13, 1, 1)), ood=False, source="simulated")


def test_inbox_unit_reasons():
    """No Zenoh needed: handle() is the path the subscriber callback takes."""
    c = Counters()
    ib = Inbox(None, keys.ALL_POSE3D, Pose3D, c, max_age_s=0.5, queue=8)
    now = time.time()
    assert ib.handle("k", encode(make_pose(1, now - 0.2)))
    assert ib.handle("k", encode(make_pose(2, now - 1.0))) is None  # stale
    assert ib.handle("k", encode(make_pose(3, now - 0.3))) is None  # older than the last accepted
    assert ib.handle("k", encode(make_pose(1, now - 0.2))) is None  # duplicate
    d = _to_wire(make_pose(4)); d["covs"] = encode_array(np.zeros((13, 3, 2)))
    assert ib.handle("k", msgpack.packb(d)) is None
    assert ib.handle("k", encode(make_pose(0, now))) is not None  # restarted producer: seq reset, time forward
    snap = c.snapshot()
    assert snap["rejected.stale"] == 1 and snap["rejected.out_of_order"] == 2 and snap["rejected.shape"] == 1
    assert snap["accepted.pose3d"] == 2


def test_a_payload_on_another_key_is_rejected():
    """Access control grants keys, not payloads: h0's pose on h1's key is nobody's, and it does not touch
    the order bookkeeping of the key it came on."""
    c = Counters()
    ib = Inbox(None, keys.ALL_POSE3D, Pose3D, c, key_of=lambda m: keys.pose3d(m.human))
    now = time.time()
    assert ib.handle(keys.pose3d("h1"), encode(make_pose(5, now))) is None
    assert c.get("rejected.key") == 1 and keys.pose3d("h1") not in ib.latest()
    assert ib.handle(keys.pose3d("h1"), encode(make_pose(5, now).model_copy(update={"human": "h1"})))
    assert ib.handle(keys.pose3d("h0"), encode(make_pose(1, now)))
    assert c.get("accepted.pose3d") == 2


def test_inbox_over_router(client_factory):
    pub_s, sub_s = client_factory(), client_factory()
    c = Counters()
    ib = Inbox(sub_s, keys.ALL_POSE3D, Pose3D, c, max_age_s=1.0, queue=16)
    pub = safety_publisher(pub_s, keys.pose3d("h0"))
    deadline = time.time() + 5
    while not pub.matching_status.matching and time.time() < deadline:
        time.sleep(0.01)
    for i in range(5):
        pub.put(encode(make_pose(i)))
    pub.put(b"not msgpack")
    got = []
    while len(got) < 5 and time.time() < deadline:
        r = ib.get(0.5)
        if r:
            got.append(r.msg.seq)
    assert got == [0, 1, 2, 3, 4]
    time.sleep(0.2)
    assert c.get("rejected.malformed") == 1
    assert ib.latest()[keys.pose3d("h0")].msg.seq == 4
