"""Named, scripted HRC scenarios: what each simulated person does, as a list of phases.

Positions are given in a person's *approach frame*: origin at the robot base, x towards where the
person starts (rotated by ``azimuth_deg`` about z into the world). Distances are from the robot
base. A person's script loops; the simulator appends the walk back to the start (see
``scripted.py``), so every script only says the interesting part. Add a scenario by adding an entry
to :data:`SCENARIOS`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PhaseKind = Literal["stand", "walk", "reach", "hold", "retract", "turn", "step_back"]


@dataclass(frozen=True)
class Phase:
    """One scripted phase. Only the fields its ``kind`` uses matter:

    stand/hold: ``duration`` s; walk: to ``distance`` m from the robot at cruise ``speed`` m/s
    (turning first if needed); step_back: ``distance`` m backwards at ``speed``; reach: wrist of
    ``arm`` to ``target`` (approach frame, m) with peak wrist speed ``speed`` (minimum-jerk);
    retract: wrist back to rest at peak ``speed``; turn: ``angle_deg`` (left positive) at peak
    ``rate_dps`` deg/s."""

    kind: PhaseKind
    duration: float = 0.0
    speed: float = 0.0
    distance: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    arm: Literal["l", "r"] = "r"
    angle_deg: float = 0.0
    rate_dps: float = 90.0


def stand(duration: float) -> Phase:
    return Phase("stand", duration=duration)


def walk(distance: float, speed: float) -> Phase:
    return Phase("walk", distance=distance, speed=speed)


def step_back(distance: float, speed: float) -> Phase:
    return Phase("step_back", distance=distance, speed=speed)


def reach(target: tuple[float, float, float], speed: float, arm: Literal["l", "r"] = "r") -> Phase:
    return Phase("reach", target=target, speed=speed, arm=arm)


def hold(duration: float) -> Phase:
    return Phase("hold", duration=duration)


def retract(speed: float) -> Phase:
    return Phase("retract", speed=speed)


def turn(angle_deg: float, rate_dps: float = 90.0) -> Phase:
    return Phase("turn", angle_deg=angle_deg, rate_dps=rate_dps)


@dataclass(frozen=True)
class HumanScript:
    """One person: start ``start_distance`` m from the robot along ``azimuth_deg`` (world, from +x),
    stature ``height`` m, script ``phases``, starting ``time_offset_s`` into its loop."""

    phases: tuple[Phase, ...]
    start_distance: float = 3.0
    azimuth_deg: float = 0.0
    height: float = 1.75
    time_offset_s: float = 0.0
    return_speed: float = 1.2


@dataclass(frozen=True)
class Scenario:
    """A named scenario: the people in the cell (ids ``h0``, ``h1``, ... in this order) and the cap on
    every joint's speed (m/s), which the simulator enforces by slowing its script down locally.

    The seed jitters stature (±3 %), start azimuth (±``azimuth_jitter_deg``), start distance
    (±``distance_jitter_m``), reach targets (±5 cm) and stand/hold durations (±20 %)."""

    name: str
    humans: tuple[HumanScript, ...]
    speed_cap_mps: float = 2.0
    azimuth_jitter_deg: float = 10.0
    distance_jitter_m: float = 0.2
    description: str = ""


# Workspace point the default reach goes for: 0.45 m from the base towards the person, 1.0 m high.
_REACH_TARGET = (0.45, 0.10, 1.0)

_APPROACH_REACH = HumanScript(phases=(
    stand(1.0),
    walk(distance=0.95, speed=1.2),
    reach(_REACH_TARGET, speed=2.0, arm="r"),
    hold(1.0),
    retract(speed=1.5),
    turn(90.0),
    turn(-90.0),
    step_back(distance=0.8, speed=0.8),
    stand(0.8),
))

# Shared-table work (the shield scenarios of bench/bench_shield.py): the person stands at a table
# edge TABLE_EDGE_M from the robot base, outside the robot's reach (a Panda reaches 0.855 m) but
# inside the ISO 13855 protective distance of a 2.0 m/s set, and steps in to TABLE_STEP_IN_M to reach
# into the robot's pick-and-place region (the wrist gets within about 0.52 m of the base).
TABLE_EDGE_M = 1.1
TABLE_STEP_IN_M = 0.7
_TABLE_REACH_A = (0.35, 0.05, 0.45)
_TABLE_REACH_B = (0.35, -0.10, 0.60)

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "approach_reach", (_APPROACH_REACH,),
            description="walk towards the robot, reach into the workspace with the right arm, "
                        "turn, step back, walk back to the start (the foundation's HRC scenario)",
        ),
        Scenario(
            "walk_toward_1p6", (HumanScript(phases=(stand(1.0), walk(0.9, 1.6), stand(1.5))),),
            description="walk straight towards the robot at 1.6 m/s (ISO 13855 walking speed)",
        ),
        Scenario(
            "reach_2p0",
            (HumanScript(start_distance=1.0, phases=(
                stand(1.0), reach(_REACH_TARGET, 2.0), hold(0.5), retract(2.0),
                stand(1.0), reach((0.40, -0.15, 1.15), 2.0), hold(0.5), retract(2.0),
            )),),
            description="stand near the robot and reach into the workspace at 2.0 m/s peak wrist speed",
        ),
        Scenario(
            "sprint_2p5", (HumanScript(start_distance=4.0, phases=(stand(1.0), walk(1.0, 2.5), stand(1.0))),),
            speed_cap_mps=3.0,
            description="run towards the robot at 2.5 m/s (exceeds the ISO walking speed; joints capped at 3 m/s)",
        ),
        Scenario(
            "sprint_reach_2p5",
            (HumanScript(start_distance=4.0, phases=(
                stand(1.0), walk(0.6, 2.5), reach((0.30, 0.0, 0.55), 2.5), hold(0.6), retract(2.0), stand(1.0),
            )),),
            speed_cap_mps=3.0,
            description="run at 2.5 m/s to 0.6 m from the robot and reach at 2.5 m/s peak wrist speed into "
                        "its pick-and-place path (the ready pose in front); exceeds a 2.0 m/s speed bound",
        ),
        Scenario(
            "table_walk_1p6", (HumanScript(phases=(stand(1.0), walk(TABLE_EDGE_M, 1.6), stand(12.0))),),
            description=f"walk towards the robot at 1.6 m/s and work at the table edge {TABLE_EDGE_M} m from its base",
        ),
        Scenario(
            "table_reach_2p0",
            (HumanScript(start_distance=TABLE_EDGE_M, phases=(
                stand(2.5), walk(TABLE_STEP_IN_M, 1.0), reach(_TABLE_REACH_A, 2.0), hold(0.5), retract(2.0),
                step_back(TABLE_EDGE_M - TABLE_STEP_IN_M, 0.8),
                stand(2.5), walk(TABLE_STEP_IN_M, 1.0), reach(_TABLE_REACH_B, 2.0), hold(0.5), retract(2.0),
                step_back(TABLE_EDGE_M - TABLE_STEP_IN_M, 0.8),
            )),),
            description=f"work at the table edge {TABLE_EDGE_M} m from the base; step in to {TABLE_STEP_IN_M} m "
                        "and reach into the robot's path at 2.0 m/s peak wrist speed, step back; twice",
        ),
        Scenario(
            "table_approach_reach",
            (HumanScript(phases=(
                stand(1.0), walk(TABLE_EDGE_M, 1.2), stand(5.0), walk(TABLE_STEP_IN_M, 1.0),
                reach(_TABLE_REACH_A, 2.0), hold(1.0), retract(1.5), step_back(TABLE_EDGE_M - TABLE_STEP_IN_M, 0.8),
                stand(5.0), step_back(0.8, 0.8), stand(0.8),
            )),),
            description=f"walk to the table edge {TABLE_EDGE_M} m from the base, work there, step in "
                        "and reach into the robot's path, step back to the table, work, walk back to the start",
        ),
        Scenario(
            "table_sprint_2p5",
            (HumanScript(start_distance=4.0, phases=(
                stand(1.0), walk(TABLE_EDGE_M, 2.5), stand(6.0), walk(0.6, 2.5), reach((0.30, 0.0, 0.5), 2.5),
                hold(0.6), retract(2.0), step_back(TABLE_EDGE_M - 0.6, 0.8), stand(4.0),
            )),),
            speed_cap_mps=3.0,
            description=f"run at 2.5 m/s to the table edge {TABLE_EDGE_M} m from the base, wait, then lunge at "
                        "2.5 m/s to 0.6 m and reach into the pick-and-place path, step back to the table and work; "
                        "exceeds a 2.0 m/s speed bound",
        ),
        Scenario(
            "two_person",
            (
                _APPROACH_REACH,
                HumanScript(azimuth_deg=40.0, start_distance=3.2, time_offset_s=3.0, phases=(
                    stand(2.0), walk(1.4, 1.0), stand(2.0), step_back(0.6, 0.6), stand(1.0),
                )),
            ),
            description="h0 does approach_reach; h1 approaches from 40 deg to 1.4 m, waits, steps back",
        ),
        Scenario(
            "enter_leave",
            (HumanScript(start_distance=4.2, azimuth_deg=-60.0, phases=(
                stand(7.0), walk(0.95, 1.2), reach(_REACH_TARGET, speed=2.0, arm="r"), hold(1.0),
                retract(speed=1.5), step_back(distance=0.8, speed=0.8),
            )),),
            azimuth_jitter_deg=0.0,
            description="the cell is empty for 7 s (the person waits outside both cameras' views, behind "
                        "the rig), then they come in under the cameras, reach into the workspace, step back "
                        "and walk out again",
        ),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}") from None
