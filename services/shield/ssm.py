"""ISO/TS 15066 (now ISO 10218-2:2025) protective separation distance, reported beside the set margin.

Constant-speed form: S_p = v_h (T_r + T_s) + v_r T_r + S_s + C + Z_d + Z_r, with human speed v_h, robot
reaction time T_r and stopping time T_s, robot speed v_r, stopping distance S_s, intrusion distance C
and the sensing / robot uncertainties Z_d, Z_r (docs/notes/shield.md §2.5). The shield decides on the
set-based clearance; S_p is the standard's yardstick for the same cell, for comparison only."""
from __future__ import annotations


def protective_separation_distance(
    v_human: float, t_reaction: float, t_stop: float, v_robot: float, stop_distance: float,
    intrusion: float, z_sensing: float, z_robot: float,
) -> float:
    """S_p in metres (all inputs SI: m/s, s, m)."""
    if min(v_human, t_reaction, t_stop, v_robot, stop_distance, intrusion, z_sensing, z_robot) < 0:
        raise ValueError("S_p terms must be non-negative")
    return v_human * (t_reaction + t_stop) + v_robot * t_reaction + stop_distance + intrusion + z_sensing + z_robot
