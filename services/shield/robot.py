"""Robot interface: the shield hands over verified plans; the robot executes them on its own.

A :class:`Plan` is one cycle of intended motion plus the braking tail, as path time scaling over a
:class:`~services.shield.trajectory.NominalPath`; it ends at rest. Whatever happens to the shield
afterwards (stall, crash, lost network), the executor keeps following the last plan it got and so
ends at rest on a verified motion. Two implementations of :class:`RobotInterface`:

- :class:`SimulatedRobot` (named as such): executes the plan exactly, stepped at the shield's cycle.
- :class:`ControllerAdapter`: the adapter stub for a real controller (libfranka / ROS 2 joint
  trajectory interface). It streams the plan's joint setpoints through a ``send`` callable at the
  controller period and reads the measured state through ``read``; connecting those callables to a
  real controller is the integrator's job, and nothing here claims hardware behaviour."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from services.shield.braking import Knots, PathState, Phase, duration, knots, sample_knots
from services.shield.trajectory import NominalPath


@dataclass(frozen=True)
class Plan:
    """Time scaling from ``start`` (path state at plan time 0) through ``phases``; at rest after ``end``."""

    path: NominalPath
    start: PathState
    phases: list[Phase]
    target: float  # path velocity the first cycle steers to (the speed override)

    @cached_property
    def end(self) -> float:
        return duration(self.phases)

    @cached_property
    def knots(self) -> Knots:
        """Phase starts and states, computed once (plans are sampled every cycle)."""
        return knots(self.start, self.phases)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, sdot, sddot) at plan times t [N]."""
        return sample_knots(self.knots, t)

    def state(self, t: float) -> PathState:
        s, sd, sdd = self.sample(np.array([t]))
        return PathState(float(s[0]), float(sd[0]), float(sdd[0]))

    def joints(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q [N, dof] and qdot [N, dof] at plan times t [N]."""
        s, sd, _ = self.sample(t)
        q, dq, _, _ = self.path.evaluate(s)
        return q, dq * sd[:, None]


def standstill(path: NominalPath, s: float = 0.0) -> Plan:
    """The trivial plan: at rest at s (verified by definition: contact with a robot at rest is allowed)."""
    return Plan(path, PathState(s, 0.0, 0.0), [], 0.0)


class RobotInterface(Protocol):
    plan: Plan  # the plan being executed
    t: float  # time since that plan started (s)

    def execute(self, plan: Plan) -> None:
        """Replace the plan being executed (plan time 0 = now)."""

    def step(self, dt: float) -> None:
        """Advance the robot's own clock by dt (s)."""

    def path_state(self) -> PathState:
        """Current path state (s, sdot, sddot) on the plan being executed."""

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (q, qdot) [dof] each."""


class SimulatedRobot:
    """Simulated robot: exact execution of the latest plan, on a clock stepped by the caller."""

    def __init__(self, path: NominalPath, s0: float = 0.0) -> None:
        self.plan = standstill(path, s0)
        self.t = 0.0  # time since the current plan started

    def execute(self, plan: Plan) -> None:
        self.plan = plan
        self.t = 0.0

    def step(self, dt: float) -> None:
        self.t += dt

    def path_state(self) -> PathState:
        return self.plan.state(self.t)

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        q, dq = self.plan.joints(np.array([self.t]))
        return q[0], dq[0]


class ControllerAdapter:
    """Adapter stub for a real joint controller, driven exactly like :class:`SimulatedRobot`.

    ``send(q, qdot)`` receives one setpoint per ``period_s`` of the controller (libfranka runs at
    1 kHz); ``read()`` returns the measured (q, qdot). The adapter keeps streaming the last plan when
    no new one arrives, so a stalled shield still ends in the plan's standstill. Connecting ``send``
    and ``read`` to libfranka or a ROS 2 ``JointTrajectoryController`` is left to the integrator."""

    def __init__(self, path: NominalPath, send: Callable[[np.ndarray, np.ndarray], None],
                 read: Callable[[], tuple[np.ndarray, np.ndarray]], period_s: float = 1e-3, s0: float = 0.0) -> None:
        self.plan = standstill(path, s0)
        self.send, self.read, self.period_s = send, read, period_s
        self.t = 0.0
        self._owed = 0.0

    def execute(self, plan: Plan) -> None:
        self.plan = plan
        self.t = 0.0

    def step(self, dt: float) -> None:
        self._owed += dt
        n = int(self._owed / self.period_s + 1e-9)
        if n <= 0:
            return
        times = self.t + self.period_s * np.arange(1, n + 1)
        q, dq = self.plan.joints(times)
        for k in range(n):
            self.send(q[k], dq[k])
        self.t = float(times[-1])
        self._owed -= n * self.period_s

    def path_state(self) -> PathState:
        return self.plan.state(self.t)

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        return self.read()
