"""An empty cell: the shield may run the robot only on a fresh roster that names nobody (pure decision)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from services.shield.braking import PathState
from services.shield.cell import build_cell
from services.shield.config import ShieldSettings
from services.shield.decision import cell_empty, decide, decide_verified
from services.shield.inputs import OccupancyInbox, RosterInbox, RosterState, StreamState
from services.shield.workspace import RobotCapsules
from shared import keys
from shared.codec import encode
from shared.inbox import Received
from shared.messages import Occupancy, Roster
from shared.metrics import Counters
from tests.shield.factory import person_occupancy, stream

CFG = ShieldSettings(require_producer=True)
FS = build_cell(CFG).failsafe
MOVING = PathState(1.0, 1.0, 0.0)
ROBOT = RobotCapsules(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]), np.array([0.1]))
MONO = 100.0


def roster(age: float = 0.02, humans=(), unaccounted: int = 0, rx_ago: float = 0.01,
           reject_ago: float | None = None, blind: dict[str, str] | None = None) -> RosterState:
    now = time.time()
    msg = Roster(seq=1, stamp=now - age, humans=list(humans), unaccounted=unaccounted, source="test",
                 blind_views=blind or {})
    return RosterState(Received(keys.OCCUPANCY_ROSTER, msg, now, MONO - rx_ago),
                       None if reject_ago is None else MONO - reject_ago)


def both(streams, r, alive=True):
    now = time.time()
    v1, _ = decide(streams, now, MONO, alive, ROBOT, CFG, r)
    v2, res = decide_verified(streams, now, MONO, alive, FS, MOVING, CFG, r)
    return v1, v2, res


def test_fresh_empty_roster_lets_the_robot_run_at_full_speed():
    v1, v2, res = both([], roster())
    assert v1.state == v2.state == "CONTINUE" and v1.reason == v2.reason == "cell_empty"
    assert res is not None and res.plan is not None and res.level == 1.0
    assert 0.0 < v2.data_age_s < 0.1 and v2.data_stamp > 0


# Rosters are built when the test runs (lambdas), not at collection: their age is part of what is tested.
@pytest.mark.parametrize("why, r, alive, reason", [
    ("no roster", lambda: None, True, "no_data"),
    ("someone in it", lambda: roster(humans=["h3"]), True, "unset"),  # h3 is named but has no occupancy
    ("a detection nobody accounts for", lambda: roster(unaccounted=1), True, "no_data"),
    ("capture too old", lambda: roster(age=CFG.max_data_age_s + 0.01), True, "roster"),
    ("capture ahead of the clock", lambda: roster(age=-CFG.max_future_s - 0.05), True, "roster"),
    ("no roster for longer than the watchdog", lambda: roster(rx_ago=CFG.watchdog_s + 0.01), True, "roster"),
    ("newest roster rejected", lambda: roster(reject_ago=0.0), True, "roster"),
    ("producer lost", lambda: roster(), False, "no_data"),
    ("a camera that cannot see", lambda: roster(blind={"cam1": "low_contrast"}), True, "blind_view"),
])
def test_anything_short_of_a_fresh_empty_roster_stops(why, r, alive, reason):
    v1, v2, res = both([], r(), alive)
    assert v1.state == v2.state == "STOP", why
    assert v1.reason == v2.reason == reason, (why, v1, v2)


def test_an_empty_roster_never_overrides_an_occupancy():
    now = time.time()
    near = stream(person_occupancy(0.4, stamp=now - 0.03), t_rx_mono=MONO - 0.01)
    v1, v2, _ = both([near], roster())
    assert v1.state == v2.state == "STOP" and v1.reason != "cell_empty" and v2.reason != "cell_empty"
    rejected = stream(None, t_rx_mono=0.0, reject_mono=MONO - 0.01)  # garbage on a person's key just now
    v1, v2, _ = both([rejected], roster())
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "rejected"


def test_a_blind_camera_stops_the_robot_whoever_else_is_clear():
    """Someone only the blind view would show may stand in the cell: the clear sets of the people the other
    view still sees do not run the robot; once the roster has no blind view, they do again."""
    now = time.time()
    far = stream(person_occupancy(3.0, stamp=now - 0.03), t_rx_mono=MONO - 0.01)
    v1, v2, _ = both([far], roster(humans=["h0"]))
    assert v1.state == "CONTINUE" and v2.state == "CONTINUE"  # the control: the person is far away
    v1, v2, res = both([far], roster(humans=["h0"], blind={"cam0": "frozen"}))
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "blind_view"
    assert "cam0 (frozen)" in v2.detail and res is None  # braking on the last verified plan
    stale = roster(humans=["h0"], blind={"cam0": "frozen"}, rx_ago=CFG.watchdog_s + 0.01)
    assert both([far], stale)[1].reason != "blind_view"  # an untrusted roster says nothing, blind or not


def test_roster_inbox_keeps_the_newest_and_its_rejections():
    inbox = RosterInbox(None, keys.OCCUPANCY_ROSTER, Roster, Counters(), max_age_s=CFG.max_data_age_s)
    assert inbox.state().rec is None and not cell_empty(inbox.state(), time.time(), time.monotonic(), CFG)
    msg = Roster(seq=0, stamp=time.time(), humans=[], unaccounted=0, source="test")
    inbox.handle(keys.OCCUPANCY_ROSTER, encode(msg))
    assert cell_empty(inbox.state(), time.time(), time.monotonic(), CFG)
    inbox.handle(keys.OCCUPANCY_ROSTER, b"\x93garbage")
    st = inbox.state()
    assert st.rec is not None and st.last_reject_mono is not None
    assert not cell_empty(st, time.time(), time.monotonic(), CFG)  # the newest information is missing
    inbox.handle(keys.OCCUPANCY_ROSTER, encode(msg.model_copy(update={"seq": 1, "stamp": time.time()})))
    assert cell_empty(inbox.state(), time.time(), time.monotonic(), CFG)


# ---- a person the roster names without an occupancy here: STOP (their sets were lost on the way)

def test_a_listed_person_without_an_occupancy_stops_the_robot():
    now = time.time()
    far = stream(person_occupancy(3.0, stamp=now - 0.03, human="h0"), t_rx_mono=MONO - 0.01)
    v1, v2, res = both([far], roster(humans=["h0"]))
    assert v1.state == "CONTINUE" and v2.state == "CONTINUE"  # everyone listed has a set: decide on them
    v1, v2, res = both([far], roster(humans=["h0", "h1"]))
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "unset", (v1, v2)
    assert v1.human == v2.human == "h1" and res is None  # braking on the last verified plan
    v1, v2, _ = both([], roster(humans=["h1"]))
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "unset"


def test_only_valid_messages_count_as_a_set():
    now = time.time()
    far = stream(person_occupancy(3.0, stamp=now - 0.03, human="h0"), t_rx_mono=MONO - 0.01)
    long_ago = stream(None, t_rx_mono=0.0, reject_mono=MONO - CFG.reject_hold_s - 1.0, human="h1")
    v1, v2, _ = both([far, long_ago], roster(humans=["h0", "h1"]))
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "unset"


def test_without_rosters_the_sets_decide():
    """Rosters are optional: a producer that never sent one works as before, and so does one whose only
    rosters were invalid longer than reject_hold_s ago."""
    now = time.time()
    far = stream(person_occupancy(3.0, stamp=now - 0.03, human="h0"), t_rx_mono=MONO - 0.01)
    for r in (None, RosterState(None, MONO - CFG.reject_hold_s - 0.01)):
        v1, v2, _ = both([far], r)
        assert v1.state == v2.state == "CONTINUE", r
    v1, v2, _ = both([far], RosterState(None, MONO - 0.01))  # invalid rosters only, just now: STOP a while
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "roster"


@pytest.mark.parametrize("why, r", [
    ("capture too old", lambda: roster(age=CFG.max_data_age_s + 0.01, humans=["h0", "h1"])),
    ("no roster for longer than the watchdog", lambda: roster(rx_ago=CFG.watchdog_s + 0.01, humans=["h0", "h1"])),
    ("newest roster rejected", lambda: roster(reject_ago=0.0, humans=["h0", "h1"])),
])
def test_a_roster_lost_stops_whoever_else_is_clear(why, r):
    """The newest roster is missing (invalid, late, silent): it may have named someone without sets (here
    h1) or a blind camera, so h0's clear sets do not run the robot until a trusted roster comes again."""
    now = time.time()
    far = stream(person_occupancy(3.0, stamp=now - 0.03, human="h0"), t_rx_mono=MONO - 0.01)
    v1, v2, res = both([far], r())
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "roster", (why, v1, v2)
    assert res is None  # braking on the last verified plan
    v1, v2, _ = both([far], roster(humans=["h0"]))
    assert v1.state == v2.state == "CONTINUE"


def test_a_person_deleted_after_the_roster_arrived_has_left():
    """motion sends the roster without b before b's DELETE, but the shield's two subscriptions may see them
    in either order: a roster older than the DELETE still naming b is not b without sets."""
    now = time.time()
    far = stream(person_occupancy(3.0, stamp=now - 0.03, human="h0"), t_rx_mono=MONO - 0.01)
    r = roster(humans=["h0", "h1"], rx_ago=0.02)
    left_after = StreamState(keys.occupancy("h1"), "h1", None, None, deleted_mono=MONO - 0.005)
    v1, v2, _ = both([far, left_after], r)
    assert v1.state == v2.state == "CONTINUE"
    deleted_before = StreamState(keys.occupancy("h1"), "h1", None, None, deleted_mono=MONO - 0.03)
    v1, v2, _ = both([far, deleted_before], r)  # the roster came after the DELETE and still names h1
    assert v1.state == v2.state == "STOP" and v1.reason == v2.reason == "unset"


def test_occupancy_inbox_remembers_a_delete_until_the_key_carries_a_message_again():
    inbox = OccupancyInbox(None, keys.ALL_OCCUPANCY, Occupancy, Counters(), max_age_s=CFG.max_data_age_s)
    key = keys.occupancy("h1")
    inbox.handle(key, encode(person_occupancy(3.0, human="h1")))
    (st,) = inbox.streams()
    assert st.rec is not None and st.deleted_mono is None
    t0 = time.monotonic()
    inbox.forget(key)
    (st,) = inbox.streams()
    assert st.rec is None and st.deleted_mono is not None and st.deleted_mono >= t0 and st.human == "h1"
    inbox.handle(key, encode(person_occupancy(3.0, human="h1", seq=1)))
    (st,) = inbox.streams()
    assert st.rec is not None and st.deleted_mono is None


def test_the_status_names_nobody_who_left():
    from services.shield.service import status_humans

    inbox = OccupancyInbox(None, keys.ALL_OCCUPANCY, Occupancy, Counters(), max_age_s=CFG.max_data_age_s)
    for h in ("h0", "h1"):
        inbox.handle(keys.occupancy(h), encode(person_occupancy(3.0, human=h)))
    assert status_humans(inbox.streams()) == ["h0", "h1"]
    inbox.forget(keys.occupancy("h1"))
    assert status_humans(inbox.streams()) == ["h0"] and len(inbox.streams()) == 2
    inbox.handle(keys.occupancy("h1"), b"\x93garbage")  # garbage on the key after the DELETE: named again
    assert status_humans(inbox.streams()) == ["h0", "h1"]
