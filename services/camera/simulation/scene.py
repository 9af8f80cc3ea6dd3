"""A simulated cell: the people in it, each with an id and a motion (pose as a function of time)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.camera.simulation.replay import load_h36m_motion
from services.camera.simulation.scenario import get_scenario
from services.camera.simulation.scripted import ScriptedMotion


class Motion(Protocol):
    """Anything with a deterministic pose over time: [13, 3] m, cell frame (robot base, z up)."""

    name: str
    period: float

    def pose_at(self, t: float) -> np.ndarray: ...


@dataclass(frozen=True)
class SimHuman:
    id: str
    motion: Motion


@dataclass(frozen=True)
class Scene:
    """Scenario name and its humans (ids ``h0``, ``h1``, ... unless given)."""

    name: str
    humans: tuple[SimHuman, ...]

    def poses_at(self, t: float) -> dict[str, np.ndarray]:
        return {h.id: h.motion.pose_at(t) for h in self.humans}


def human_ids(n: int, given: list[str] | None = None) -> list[str]:
    if given:
        if len(given) != n:
            raise ValueError(f"{len(given)} human ids given ({given}) for a scene with {n} people")
        return list(given)
    return [f"h{i}" for i in range(n)]


def build_scene(scenario: str, seed: int, ids: list[str] | None = None, *, h36m_dir: str = "",
                h36m_subject: str = "S5", h36m_action: str = "walking", h36m_subaction: int = 1,
                h36m_place_xy: tuple[float, float] = (2.0, 0.0), h36m_yaw_deg: float = 0.0) -> Scene:
    """The scripted scenario, or (``h36m_dir`` given) one replayed Human3.6M person."""
    if h36m_dir:
        motion = load_h36m_motion(h36m_dir, h36m_subject, h36m_action, h36m_subaction,
                                  h36m_place_xy, math.radians(h36m_yaw_deg))
        return Scene(motion.name, (SimHuman(human_ids(1, ids)[0], motion),))
    sc = get_scenario(scenario)
    names = human_ids(len(sc.humans), ids)
    return Scene(sc.name, tuple(SimHuman(names[i], ScriptedMotion(sc, i, seed)) for i in range(len(sc.humans))))
