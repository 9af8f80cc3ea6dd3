"""Scripted motion of one simulated person: phases -> a smooth, looping, speed-capped pose(t).

Compilation turns a :class:`HumanScript` into timed segments of *script time* tau, each mapping
tau to a kinematic state (position, heading, gait, reach target). A **speed governor** then maps
wall time t to tau with d tau/dt = min(1, cap / v(tau)), v = the fastest joint's speed, so no joint
ever moves faster than the scenario's cap while the path (and every bone length) is unchanged.
Everything is a pure function of (seed, t): the same seed replays the same motion.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from services.camera.simulation.human import REACH_MAX, BodyDims, BodyState, pose, rot_z
from services.camera.simulation.scenario import HumanScript, Phase, Scenario
from shared.joints import JOINT_INDEX

# Gait (per unit amplitude): hip flexion, knee flexion, arm swing (rad).
HIP_SWING = 0.35
KNEE_SWING = 0.6
ARM_SWING = 0.3
TURN_STEP_RADIUS = 0.25  # m of "gait distance" per rad turned in place (stepping on the spot)
GOVERNOR_DT = 0.005  # s of script time per governor cell
GOVERNOR_MARGIN = 0.99  # cap the cell-average speed a little below the cap (curvature inside a cell)


@dataclass(frozen=True)
class Kin:
    """Kinematic state at one instant of script time."""

    xy: tuple[float, float]
    yaw: float
    s: float = 0.0  # signed gait distance (m): drives the gait phase
    amp: float = 0.0  # gait amplitude 0..1 (0 = standing still)
    stride: float = 1.3  # m per full gait cycle
    reach: tuple[str, np.ndarray, np.ndarray] | None = None


def smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def min_jerk(u: float) -> float:
    """Minimum-jerk profile 10u^3 - 15u^4 + 6u^5; peak rate 1.875 (Flash & Hogan 1985)."""
    u = min(max(u, 0.0), 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def stride_length(speed: float, height: float) -> float:
    """Full gait-cycle length (m): longer strides when faster, scaled with stature."""
    return float(np.clip(0.8 + 0.45 * abs(speed), 0.9, 2.2)) * height / 1.75


def body_state(k: Kin) -> BodyState:
    phi = 2.0 * math.pi * k.s / k.stride
    a = k.amp
    hip_l = HIP_SWING * a * math.sin(phi)
    knee_l = KNEE_SWING * a * 0.5 * (1.0 + math.cos(phi))
    knee_r = KNEE_SWING * a * 0.5 * (1.0 - math.cos(phi))
    arm = ARM_SWING * a * math.sin(phi)
    return BodyState(xy=k.xy, yaw=k.yaw, lean=0.06 * a, hip=(hip_l, -hip_l), knee=(knee_l, knee_r),
                     shoulder=(-arm, arm), elbow=(0.25 + 0.25 * a, 0.25 + 0.25 * a), reach=k.reach)


@dataclass(frozen=True)
class Segment:
    t0: float
    duration: float
    at: Callable[[float], Kin]  # local time in [0, duration] -> state


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class ScriptCompiler:
    """Builds the segment list of one person (keeps the running end state)."""

    def __init__(self, dims: BodyDims, cap: float, az: float) -> None:
        self.dims = dims
        self.cap = cap
        self.rz = rot_z(az)
        self.segments: list[Segment] = []
        self.t = 0.0
        self.state: Kin | None = None

    def world(self, p: tuple[float, float, float]) -> np.ndarray:
        return self.rz @ np.asarray(p, float)

    def add(self, duration: float, at: Callable[[float], Kin]) -> None:
        if duration <= 0.0:
            return
        self.segments.append(Segment(self.t, duration, at))
        self.t += duration
        self.state = at(duration)

    def stand(self, duration: float) -> None:
        k = self.state
        assert k is not None
        self.add(duration, lambda _u: k)

    def turn(self, delta: float, rate: float) -> None:
        k = self.state
        assert k is not None
        if abs(delta) < 1e-6:
            return
        dur = 1.5 * abs(delta) / rate  # smoothstep's peak rate is 1.5x its mean

        def at(t: float) -> Kin:
            u = t / dur
            return replace(k, yaw=k.yaw + delta * smoothstep(u),
                           s=k.s + TURN_STEP_RADIUS * abs(delta) * smoothstep(u),
                           amp=0.35 * math.sin(math.pi * min(max(u, 0.0), 1.0)), stride=0.9)
        self.add(dur, at)

    def face(self, heading: float, rate: float = math.radians(120.0)) -> None:
        assert self.state is not None
        self.turn(_wrap(heading - self.state.yaw), rate)

    def move(self, goal_xy: np.ndarray, speed: float, backwards: bool) -> None:
        """Straight line at cruise ``speed`` with smooth start and stop (0.6 s ramps)."""
        k = self.state
        assert k is not None
        start = np.asarray(k.xy, float)
        d_vec = goal_xy - start
        dist = float(np.linalg.norm(d_vec))
        if dist < 1e-4 or speed <= 0.0:
            return
        ramp = min(0.6, dist / speed)
        dur = dist / speed + ramp
        direction = d_vec / dist
        stride = stride_length(speed, self.dims.height)
        # Gait amplitude that leaves headroom under the cap: the swinging ankle adds about
        # leg * HIP_SWING * omega on top of the body speed (omega = 2 pi v / stride).
        limb = self.dims.leg_length * HIP_SWING * 2.0 * math.pi * speed / stride
        amp_max = float(np.clip((self.cap - speed) / limb, 0.0, 1.0)) if limb > 0 else 0.0
        sign = -1.0 if backwards else 1.0

        def dist_at(t: float) -> tuple[float, float]:
            """Travelled distance and speed fraction at local time t (smoothstep ramps)."""
            t = min(max(t, 0.0), dur)
            if t < ramp:
                x = t / ramp
                return speed * ramp * (x ** 3 - 0.5 * x ** 4), smoothstep(x)
            if t <= dur - ramp:
                return speed * (0.5 * ramp + (t - ramp)), 1.0
            x = (dur - t) / ramp
            return dist - speed * ramp * (x ** 3 - 0.5 * x ** 4), smoothstep(x)

        def at(t: float) -> Kin:
            s, frac = dist_at(t)
            p = start + direction * s
            return replace(k, xy=(float(p[0]), float(p[1])), s=k.s + sign * s, amp=amp_max * frac,
                           stride=stride)
        self.add(dur, at)

    def walk(self, goal_xy: np.ndarray, speed: float) -> None:
        assert self.state is not None
        d = goal_xy - np.asarray(self.state.xy)
        if float(np.linalg.norm(d)) > 1e-4:
            self.face(math.atan2(d[1], d[0]))
        self.move(goal_xy, speed, backwards=False)

    def reach_to(self, side: str, target_w: np.ndarray | None, speed: float) -> None:
        """Wrist from where it is to ``target_w`` (None: back to rest) on a minimum-jerk path."""
        k = self.state
        assert k is not None
        rest_k = replace(k, reach=None)
        rest = pose(self.dims, body_state(rest_k))
        j_w, j_e, j_s = (JOINT_INDEX[f"{side}_{n}"] for n in ("wrist", "elbow", "shoulder"))
        w_rest, sh = rest[j_w], rest[j_s]
        axis = (w_rest - sh) / np.linalg.norm(w_rest - sh)
        pole = rest[j_e] - sh
        pole = pole - (pole @ axis) * axis  # elbow bends the way it bends at rest: no jump at u=0
        w0 = k.reach[1] if k.reach is not None else w_rest
        if target_w is None:
            w1 = w_rest
        else:  # keep the target within REACH_MAX of the arm's length (see two_link_elbow)
            off = target_w - sh
            top = REACH_MAX * self.dims.arm_length
            w1 = sh + off * min(1.0, top / max(float(np.linalg.norm(off)), 1e-9))
        dist = float(np.linalg.norm(w1 - w0))
        if dist < 1e-4:
            return
        dur = 1.875 * dist / speed  # minimum-jerk peak speed = 1.875 dist / duration

        def at(t: float) -> Kin:
            u = min_jerk(t / dur)
            if target_w is None and u >= 1.0:
                return rest_k
            return replace(k, reach=(side, w0 + (w1 - w0) * u, pole))
        self.add(dur, at)


def compile_script(script: HumanScript, cap: float, az: float, start_distance: float,
                   dims: BodyDims, jitter: Callable[[int, Phase], Phase]) -> tuple[list[Segment], Kin]:
    """Segments of one loop (script + the way back to the start), and the start state.
    ``jitter(i, phase)`` returns the seeded variant of phase i."""
    c = ScriptCompiler(dims, cap, az)
    start_xy = c.world((start_distance, 0.0, 0.0))[:2]
    start = Kin(xy=(float(start_xy[0]), float(start_xy[1])), yaw=_wrap(az + math.pi))
    c.state = start
    reach_side: str | None = None
    for i, raw in enumerate(script.phases):
        ph = jitter(i, raw)
        if ph.kind in ("stand", "hold"):
            c.stand(ph.duration)
        elif ph.kind == "walk":
            c.walk(c.world((ph.distance, 0.0, 0.0))[:2], ph.speed)
        elif ph.kind == "step_back":
            k = c.state
            assert k is not None
            back = np.asarray(k.xy) - ph.distance * np.array([math.cos(k.yaw), math.sin(k.yaw)])
            c.move(back, ph.speed, backwards=True)
        elif ph.kind == "turn":
            c.turn(math.radians(ph.angle_deg), math.radians(ph.rate_dps))
        elif ph.kind == "reach":
            reach_side = ph.arm
            c.reach_to(ph.arm, c.world(ph.target), ph.speed)
        elif ph.kind == "retract":
            if reach_side is not None:
                c.reach_to(reach_side, None, ph.speed)
                reach_side = None
        else:  # pragma: no cover - Literal guards this
            raise ValueError(f"unknown phase kind {ph.kind!r}")
    if reach_side is not None:
        c.reach_to(reach_side, None, 1.0)
    # Back to the start, facing the robot again, so the loop closes without a jump.
    c.walk(np.asarray(start.xy), script.return_speed)
    c.face(start.yaw)
    c.stand(0.5)
    return c.segments, start


class ScriptedMotion:
    """Looping, speed-capped motion of one scripted person: :meth:`pose_at` (t s) -> [13, 3] m."""

    def __init__(self, scenario: Scenario, index: int, seed: int) -> None:
        script = scenario.humans[index]
        rng = np.random.default_rng([seed, index])
        self.name = scenario.name
        self.cap = scenario.speed_cap_mps
        self.dims = BodyDims(height=script.height * float(np.clip(1.0 + 0.03 * rng.standard_normal(), 0.92, 1.08)))
        az = math.radians(script.azimuth_deg + rng.uniform(-1.0, 1.0) * scenario.azimuth_jitter_deg)
        dist = script.start_distance + rng.uniform(-1.0, 1.0) * scenario.distance_jitter_m
        offsets = rng.uniform(-0.05, 0.05, size=(len(script.phases), 3))
        scales = rng.uniform(0.8, 1.2, size=len(script.phases))

        def jitter(i: int, ph: Phase) -> Phase:
            if ph.kind in ("stand", "hold"):
                return replace(ph, duration=ph.duration * float(scales[i]))
            if ph.kind == "reach":
                return replace(ph, target=tuple(float(x) for x in np.asarray(ph.target) + offsets[i]))
            return ph

        self.segments, self.start = compile_script(script, self.cap, az, dist, self.dims, jitter)
        self._t0s = [s.t0 for s in self.segments]
        self.script_duration = self.segments[-1].t0 + self.segments[-1].duration
        self.time_offset = script.time_offset_s
        self._govern()

    def script_pose(self, tau: float) -> np.ndarray:
        """Pose at script time ``tau`` (before the speed governor)."""
        tau = min(max(tau, 0.0), self.script_duration)
        i = max(bisect.bisect_right(self._t0s, tau) - 1, 0)
        seg = self.segments[i]
        return pose(self.dims, body_state(seg.at(min(tau - seg.t0, seg.duration))))

    def _govern(self) -> None:
        n = max(int(math.ceil(self.script_duration / GOVERNOR_DT)), 1)
        tau = np.linspace(0.0, self.script_duration, n + 1)
        poses = np.stack([self.script_pose(float(x)) for x in tau])
        v = np.linalg.norm(np.diff(poses, axis=0), axis=2).max(axis=1) / np.diff(tau)
        # A cell's neighbours' speeds too: a peak narrower than a cell is not averaged away.
        v = np.maximum(v, np.maximum(np.concatenate([v[1:], v[-1:]]), np.concatenate([v[:1], v[:-1]])))
        rate = np.minimum(1.0, GOVERNOR_MARGIN * self.cap / np.maximum(v, 1e-12))
        self._tau = tau
        self._t = np.concatenate([[0.0], np.cumsum(np.diff(tau) / rate)])
        self.period = float(self._t[-1])
        self.slowed_fraction = float((rate < 1.0).mean())

    def script_time(self, t: float) -> float:
        local = (t - self.time_offset) % self.period
        return float(np.interp(local, self._t, self._tau))

    def pose_at(self, t: float) -> np.ndarray:
        return self.script_pose(self.script_time(t))
