"""The executor's reading of a command log (deploy/probe.py) against a brute-force oracle: sample the
state on a fine grid straight from the definition (newest command wins; void after valid_until)."""
from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from deploy.probe import first_moving, first_stop, timeline

STATES = ["CONTINUE", "SLOW", "STOP"]
GRID = 1e-3


def _state_at(cmds: list[dict], t: float) -> str:
    older = [c for c in cmds if c["t"] <= t]
    if not older:
        return "STOP"
    c = older[-1]
    return "STOP" if c["state"] == "STOP" or t > c["valid_until"] else c["state"]


commands = st.lists(
    st.tuples(st.floats(0.002, 0.06), st.sampled_from(STATES), st.floats(0.0, 0.05)), min_size=1, max_size=40
).map(lambda xs: _build(xs))


def _build(xs: list[tuple[float, str, float]]) -> list[dict]:
    t, out = 0.0, []
    for dt, state, validity in xs:
        t += round(dt, 3)
        out.append({"t": t, "state": state, "reason": state.lower(), "valid_until": t + round(validity, 3)})
    return out


@settings(max_examples=150, deadline=None)
@given(commands, st.floats(0.0, 1.0))
@example(_build([(0.0497, "CONTINUE", 0.0), (0.004, "CONTINUE", 0.0), (0.004, "CONTINUE", 0.0), (0.004, "CONTINUE", 0.0),
                 (0.006, "CONTINUE", 0.0), (0.004, "CONTINUE", 0.031)]), 0.0719054)  # expired 0.1 ms before a command
def test_first_stop_matches_brute_force(cmds: list[dict], after: float) -> None:
    end = cmds[-1]["t"] + 0.1
    # from ``after`` itself: a grid rounded to the ms could start past a sub-ms STOP span right at ``after``
    grid = np.arange(after, end, GRID)
    stopped = [g for g in grid if _state_at(cmds, g + 1e-9) == "STOP" and g >= cmds[0]["t"]]
    got = first_stop(timeline(cmds, end), after)
    if not stopped:
        assert got is None or got.t0 > end - 2 * GRID
    else:
        assert got is not None
        assert abs(got.t0 - max(stopped[0], after)) <= 1.5 * GRID, (got, stopped[0])


def _oracle_moving(cmds: list[dict], after: float, need: int, end: float) -> float | None:
    grid = after + GRID * np.arange(int((end - after) / GRID) + 1)
    # sampled at g + 1e-9 throughout (also the start check): a 1 ms span starting on a grid point that
    # float rounding puts 1e-18 s early must still be seen
    moving = np.array([_state_at(cmds, g + 1e-9) != "STOP" and g + 1e-9 >= cmds[0]["t"] for g in grid])
    for i in range(len(grid)):
        if moving[i] and i + max(need, 1) <= len(grid) and moving[i:i + max(need, 1)].all():
            return float(grid[i])
    return None


@settings(max_examples=150, deadline=None)
@given(commands, st.floats(0.0, 0.5), st.floats(0.0, 0.1))
@example(_build([(0.03515625, "CONTINUE", 0.0011612860908653546)]), 0.005, 0.0)  # 1 ms span on a rounded grid point
@example(_build([(0.03125, "CONTINUE", 0.007291314885830881)] * 2), 0.0, 0.007)  # two runs of exactly hold_s; the
# first lasts 0.038 - 0.031 = 0.00699999... s in float64 and used to be passed over for the second
def test_first_moving_matches_brute_force(cmds: list[dict], after: float, hold: float) -> None:
    end = cmds[-1]["t"] + 0.1
    got = first_moving(timeline(cmds, end), after, hold)
    need = int(round(hold / GRID))
    # a run whose length is within a couple of grid steps of 'hold' may go either way on the grid
    expects = [_oracle_moving(cmds, after, need + d, end) for d in (-2, -1, 0, 1, 2)]
    ok = [(e is None and (got is None or got > end - hold - 3 * GRID)) or
          (e is not None and got is not None and abs(got - e) <= 2.5 * GRID) for e in expects]
    assert any(ok), (got, expects)


def test_expiry_is_a_stop_and_a_stop_command_too() -> None:
    cmds = [{"t": 1.0, "state": "CONTINUE", "reason": "clear", "valid_until": 1.03},
            {"t": 1.01, "state": "CONTINUE", "reason": "clear", "valid_until": 1.04},
            {"t": 1.2, "state": "CONTINUE", "reason": "clear", "valid_until": 1.23},
            {"t": 1.21, "state": "STOP", "reason": "watchdog", "valid_until": 1.24}]
    sp = timeline(cmds, 1.3)
    s = first_stop(sp, 1.0)
    assert s is not None and abs(s.t0 - 1.04) < 1e-9 and s.reason == "expired"
    s = first_stop(sp, 1.1)
    assert s is not None and s.t0 == 1.1  # still expired at 1.1
    s = first_stop(sp, 1.2)
    assert s is not None and s.t0 == 1.21 and s.reason == "watchdog"
    assert first_moving(sp, 1.0, 0.02) == 1.0
    assert first_moving(sp, 1.0, 0.05) is None
