"""Pydantic v2 models of every wire message (the contract; docs/wire.md describes each field).

Units: metres, seconds; stamps are capture times in UNIX-epoch seconds; world frame = robot base
frame (z up). Joint axes follow :data:`shared.joints.JOINT_NAMES`. Validation is strict: a message
that decodes is consistent (shapes), finite, has symmetric PSD covariances and a sane stamp.
"""
from __future__ import annotations

import math
import time
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from shared.errors import WireError
from shared.joints import NUM_JOINTS
from shared.keys import is_id

WIRE_VERSION = 1
# A capture stamp before 2000-01-01 or more than this far in the future is not sane.
EARLIEST_STAMP = 946_684_800.0
MAX_FUTURE_S = 2.0
# No cell is larger: a coordinate or radius beyond this is corrupt, and squaring one near 1e200 overflows to inf
# and then NaN in a consumer's distance (a NaN clearance passes no "<=" check).
MAX_EXTENT_M = 1e4
PSD_TOL = 1e-9  # relative tolerance for symmetry / negative eigenvalues (scaled by the matrix norm)


MAX_F64_ELEMENTS = 8 * 1024 * 1024  # 64 MiB as float64: a byte array cannot grow eightfold on conversion


def _as_f64(value: Any) -> np.ndarray:
    """Real numbers only: strings, bools and objects are no coordinates, even where numpy would convert them."""
    try:
        a = value if isinstance(value, np.ndarray) else np.array(value)
    except (TypeError, ValueError) as exc:
        raise WireError("schema", f"not a numeric array: {exc}") from None
    if a.dtype.kind not in "fiu":
        raise WireError("schema", f"not a numeric array (dtype {a.dtype})")
    if a.size > MAX_F64_ELEMENTS:
        raise WireError("shape", f"array of {a.size} elements is larger than any message needs")
    return a.astype(np.float64)


def _as_bool(value: Any) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype != np.bool_:
        if a.dtype.kind not in "iu" or (a.size and not np.isin(a, (0, 1)).all()):
            raise WireError("schema", "mask must be boolean")
        a = a.astype(bool)
    return a


def _as_int(value: Any) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype.kind not in "iu":
        raise WireError("schema", "index array must be integer")
    return a.astype(np.int64)


F64 = Annotated[np.ndarray, BeforeValidator(_as_f64)]
Mask = Annotated[np.ndarray, BeforeValidator(_as_bool)]
Idx = Annotated[np.ndarray, BeforeValidator(_as_int)]


def check_shape(name: str, a: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "x".join("*" if s is None else str(s) for s in shape)
        raise WireError("shape", f"{name} has shape {a.shape}, expected {want}")


def check_finite(name: str, a: np.ndarray) -> None:
    if not np.isfinite(a).all():
        raise WireError("nonfinite", f"{name} contains NaN or Inf")


def check_extent(name: str, a: np.ndarray) -> None:
    if a.size and np.abs(a).max() > MAX_EXTENT_M:
        raise WireError("schema", f"{name} has a value beyond {MAX_EXTENT_M:g} m")


def check_psd(name: str, c: np.ndarray) -> None:
    """Symmetric positive semi-definite within a relative tolerance (batched over leading axes)."""
    scale = np.maximum(np.abs(c).max(axis=(-1, -2), initial=0.0), 1e-12)
    asym = np.abs(c - np.swapaxes(c, -1, -2)).max(axis=(-1, -2), initial=0.0)
    if (asym > 1e-6 * scale + 1e-15).any():
        raise WireError("not_psd", f"{name} not symmetric")
    if c.size and (np.linalg.eigvalsh(0.5 * (c + np.swapaxes(c, -1, -2))).min(axis=-1) < -1e-6 * scale).any():
        raise WireError("not_psd", f"{name} has a negative eigenvalue")


def check_stamp(name: str, t: float, now: float | None = None) -> None:
    now = time.time() if now is None else now
    if not math.isfinite(t) or t < EARLIEST_STAMP or t > now + MAX_FUTURE_S:
        raise WireError("stamp", f"{name}={t!r} is not a sane UNIX-epoch capture stamp (now {now:.3f})")


class WireModel(BaseModel):
    """Base of every message: a version field, arrays allowed, unknown fields refused, and no NaN or
    infinity in any float field (an ``inf`` validity stamp or speed bound would pass every ``<`` check)."""

    model_config = ConfigDict(arbitrary_types_allowed=True, extra="forbid", frozen=False, allow_inf_nan=False)
    # Fields a producer may leave out (added after wire v1 went out); off the wire every other one must be there.
    WIRE_OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    v: int = WIRE_VERSION

    @model_validator(mode="before")
    @classmethod
    def _present(cls, data: Any, info: ValidationInfo) -> Any:
        """Off the wire (codec context), a field with a default is still required: a producer that drops
        ``ood`` or ``fallback`` must not be read as saying False."""
        if isinstance(data, dict) and info.context and info.context.get("wire"):
            missing = sorted(set(cls.model_fields) - set(data) - cls.WIRE_OPTIONAL)
            if "v" in missing:
                raise WireError("version", "message has no wire version field 'v'")
            if missing:
                raise WireError("schema", f"{cls.__name__} is missing {', '.join(missing)}")
        return data

    @field_validator("v", mode="before")
    @classmethod
    def _major(cls, v: Any) -> int:
        if not isinstance(v, int) or isinstance(v, bool) or v != WIRE_VERSION:
            raise WireError("version", f"wire version {v!r} not supported (this build speaks {WIRE_VERSION})")
        return v


class Stamped(WireModel):
    """Messages derived from a capture: ``stamp`` is the capture time of the frames they come from."""

    seq: int = Field(ge=0)
    stamp: float

    @model_validator(mode="after")
    def _stamp(self) -> "Stamped":
        check_stamp("stamp", self.stamp)
        return self


# ---------------------------------------------------------------- camera


class CameraModel(WireModel):
    """One pinhole camera, OpenCV conventions: x_cam = R @ x_world + t; pixels = K @ x_cam / z."""

    cam: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    K: F64
    dist: F64  # OpenCV distortion (k1, k2, p1, p2[, k3...]), 4, 5, 8, 12 or 14 values
    R: F64
    t: F64

    @model_validator(mode="after")
    def _check(self) -> "CameraModel":
        check_shape("K", self.K, (3, 3))
        check_shape("R", self.R, (3, 3))
        check_shape("t", self.t, (3,))
        check_shape("dist", self.dist, (None,))
        if self.dist.shape[0] not in (4, 5, 8, 12, 14):
            raise WireError("shape", f"dist has {self.dist.shape[0]} values; OpenCV takes 4, 5, 8, 12 or 14")
        for n in ("K", "dist", "R", "t"):
            check_finite(n, getattr(self, n))
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-6) or np.linalg.det(self.R) < 0:
            raise WireError("schema", "R is not a rotation matrix")
        return self

    def projection(self) -> np.ndarray:
        """3x4 projection matrix P = K [R | t] (world -> undistorted pixels)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])


class Calibration(WireModel):
    """All cameras of the cell; served by the camera service on the calibration queryable."""

    stamp: float
    frame_id: Literal["world"] = "world"
    cameras: list[CameraModel] = Field(min_length=1)

    def camera(self, cam: str) -> CameraModel:
        for c in self.cameras:
            if c.cam == cam:
                return c
        raise KeyError(cam)


class Frame(Stamped):
    """One camera image. ``encoding`` 'jpeg' (data = JPEG bytes) or 'bgr8' (raw HxWx3 uint8)."""

    cam: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    encoding: Literal["jpeg", "bgr8"]
    data: bytes
    source: str = "camera"

    @model_validator(mode="after")
    def _size(self) -> "Frame":
        if self.encoding == "bgr8" and len(self.data) != self.width * self.height * 3:
            raise WireError("shape", f"bgr8 frame has {len(self.data)} bytes for {self.width}x{self.height}")
        return self


class SimTruth(Stamped):
    """Simulator-only ground truth for evaluation and the simulated detector (never used by a real
    pipeline). ``joints2d[c]`` are the pixels of ``joints`` in ``cams[c]`` (distortion applied)."""

    human: str
    scenario: str
    joints: F64  # [J, 3] m, world
    cams: list[str]
    joints2d: F64  # [C, J, 2] px
    in_view: Mask  # [C, J]
    depth: F64  # [C, J] m, camera z
    source: Literal["simulated"] = "simulated"

    @model_validator(mode="after")
    def _check(self) -> "SimTruth":
        c = len(self.cams)
        check_shape("joints", self.joints, (NUM_JOINTS, 3))
        check_shape("joints2d", self.joints2d, (c, NUM_JOINTS, 2))
        check_shape("in_view", self.in_view, (c, NUM_JOINTS))
        check_shape("depth", self.depth, (c, NUM_JOINTS))
        for n in ("joints", "joints2d", "depth"):
            check_finite(n, getattr(self, n))
        return self


# ---------------------------------------------------------------- pose


class Pose3D(Stamped):
    """Triangulated 3D pose of one person with per-joint 3x3 covariances (m^2).

    ``ood`` True means the pose must not be used (Algorithm 1 takes the OOD branch); then
    ``joints``/``covs`` may be absent (missing person)."""

    human: str
    frame_id: Literal["world"] = "world"
    joints: F64 | None = None  # [J, 3]
    covs: F64 | None = None  # [J, 3, 3]
    ood: bool
    ood_score: float | None = None  # SLU_2D or simulator score; None when not computed
    ood_reason: str = ""
    source: str  # 'simulated' | 'yolo' | ...

    @model_validator(mode="after")
    def _check(self) -> "Pose3D":
        if (self.joints is None) != (self.covs is None):
            raise WireError("schema", "joints and covs go together")
        if self.joints is None:
            if not self.ood:
                raise WireError("schema", "a valid (non-OOD) pose needs joints and covs")
            return self
        check_shape("joints", self.joints, (NUM_JOINTS, 3))
        check_shape("covs", self.covs, (NUM_JOINTS, 3, 3))
        check_finite("joints", self.joints)
        check_finite("covs", self.covs)
        check_extent("joints", self.joints)
        check_psd("covs", self.covs)
        if self.ood_score is not None and not math.isfinite(self.ood_score):
            raise WireError("nonfinite", "ood_score")
        return self


class Roster(Stamped):
    """Everyone the cameras account for at capture ``stamp``: the ids published for that capture.

    Why: without it an empty cell and a silent pipeline look the same (no occupancy at all), so a shield
    could only stop. pose2d sends one per processed stereo tick (``hrc/roster/pose3d/<instance>``); motion
    relays it with the ids it still holds sets for (``hrc/roster/occupancy``). ``unaccounted`` counts
    detections of that capture that reached no published id (too weak to place a viewing ray; with
    pose2d's single-view guard off, a ray nobody explains). ``blind_views`` names the cameras whose image
    of that capture could not have shown a person (value: why, ``low_contrast`` for a covered lens, a dark
    room or glare, ``frozen`` for a camera repeating its last image, ``occluded`` for a partly covered lens
    against a reference image; services/pose2d/view_health.py): no detection there says nothing about the
    cell. A cell is known to be clear only when ``humans`` is empty, ``unaccounted`` is 0 and no view is
    blind."""

    humans: list[str]
    unaccounted: int = Field(ge=0)
    source: str  # 'simulated' | 'yolo' | ...
    blind_views: dict[str, str] = Field(default_factory=dict)  # cam -> reason

    WIRE_OPTIONAL: ClassVar[frozenset[str]] = frozenset({"blind_views"})  # pose2d before the view checks

    @field_validator("blind_views")
    @classmethod
    def _views(cls, v: dict[str, str]) -> dict[str, str]:
        bad = [c for c, why in v.items() if not c or not why]
        if bad:
            raise WireError("schema", f"blind_views {v!r}: each camera needs a name and a reason")
        return v

    @field_validator("humans")
    @classmethod
    def _ids(cls, v: list[str]) -> list[str]:
        bad = [h for h in v if not is_id(h)]
        if bad:
            raise WireError("schema", f"roster ids {bad} are not valid human ids")
        if len(set(v)) != len(v):
            raise WireError("schema", "roster ids repeat")
        return v


# ---------------------------------------------------------------- motion


class MotionPrediction(Stamped):
    """Algorithm 1's motion buffer M after this tick: K_P future steps at ``t = stamp + (k+1) dt``.

    ``valid[k]`` False marks slots vacated by shifting (the paper's NaN); their values are zero."""

    human: str
    frame_id: Literal["world"] = "world"
    dt: float = Field(gt=0)
    means: F64  # [K_P, J, 3]
    covs: F64  # [K_P, J, 3, 3]
    valid: Mask  # [K_P]
    accepted: bool  # True: new prediction accepted this tick; False: shifted prior prediction
    pose_valid: bool  # v_k of this tick
    motion_ood: bool
    ood_score: float | None = None
    predictor: str

    @model_validator(mode="after")
    def _check(self) -> "MotionPrediction":
        kp = self.means.shape[0] if self.means.ndim == 3 else -1
        check_shape("means", self.means, (None, NUM_JOINTS, 3))
        check_shape("covs", self.covs, (kp, NUM_JOINTS, 3, 3))
        check_shape("valid", self.valid, (kp,))
        check_finite("means", self.means)
        check_extent("means", self.means)
        check_finite("covs", self.covs)
        check_psd("covs", self.covs)
        return self


class Occupancy(Stamped):
    """Reachable occupancy of one person: spheres per step and joint, and body-part capsules.

    Step s (0..K) covers time ``stamp + t_offsets[s]``; step 0 is the current estimate. Between steps a
    consumer grows radii at ``v_max`` (time-continuous extension, see shared/reachability.py). A capsule
    of part p at step s is the segment centers[s, a]-centers[s, b] with radius part_radii[s, p]."""

    human: str
    frame_id: Literal["world"] = "world"
    mode: Literal["iso13855", "conformal"]
    epsilon: float | None = None  # 1 - coverage; None for ISO 13855 sets
    calibration_id: str = ""
    model_id: str
    v_max: float = Field(gt=0)
    t_offsets: F64  # [K+1] s, t_offsets[0] == 0, strictly increasing
    centers: F64  # [K+1, J, 3] m
    radii: F64  # [K+1, J] m
    valid: Mask  # [K+1]; False: no set for this step (consumer must fall back)
    parts: list[str]
    part_joints: Idx  # [P, 2]
    part_radii: F64  # [K+1, P] m (includes half the body-part thickness)
    fallback: bool = False  # True: ISO sets used because the model input is OOD / missing
    ood: bool = False
    flags: list[str] = []  # advisory monitors, e.g. 'aci_drift' (never changes the certified sets)

    @model_validator(mode="after")
    def _check(self) -> "Occupancy":
        check_shape("t_offsets", self.t_offsets, (None,))
        s = self.t_offsets.shape[0]
        check_shape("centers", self.centers, (s, NUM_JOINTS, 3))
        check_shape("radii", self.radii, (s, NUM_JOINTS))
        check_shape("valid", self.valid, (s,))
        p = len(self.parts)
        check_shape("part_joints", self.part_joints, (p, 2))
        check_shape("part_radii", self.part_radii, (s, p))
        for n in ("t_offsets", "centers", "radii", "part_radii"):
            check_finite(n, getattr(self, n))
        if s < 1 or self.t_offsets[0] != 0.0 or (np.diff(self.t_offsets) <= 0).any():
            raise WireError("schema", "t_offsets must start at 0 and increase strictly")
        for n in ("centers", "radii", "part_radii"):
            check_extent(n, getattr(self, n))
        if (self.radii < 0).any() or (self.part_radii < 0).any():
            raise WireError("schema", "negative radius")
        if p and ((self.part_joints < 0).any() or (self.part_joints >= NUM_JOINTS).any()):
            raise WireError("schema", "part_joints index out of range")
        # A consumer may check the capsules alone, so they must hold every joint's ball: each joint ends a
        # part, and a part's radius is at least its two joints' (shared.body.part_radii adds the thickness).
        uncovered = sorted(set(range(NUM_JOINTS)) - set(self.part_joints.ravel().tolist()))
        if uncovered:
            raise WireError("schema", f"no body part covers joint(s) {uncovered}")
        ends = np.maximum(self.radii[:, self.part_joints[:, 0]], self.radii[:, self.part_joints[:, 1]])
        if (self.part_radii < ends - 1e-9).any():
            raise WireError("schema", "a part's radius is smaller than one of its joints' balls")
        if self.epsilon is not None and not 0.0 < self.epsilon < 1.0:
            raise WireError("schema", "epsilon must be in (0, 1)")
        return self


# ---------------------------------------------------------------- shield

ShieldState = Literal["CONTINUE", "SLOW", "STOP"]


class ShieldCommand(Stamped):
    """What the robot must do now. ``stamp`` = decision time; ``data_stamp`` = capture stamp of the
    occupancy it was verified against (0 when none). ``plan_t`` [N] s from stamp, ``plan_q`` [N, dof]
    rad: the verified plan to standstill (empty when the robot has no joint model)."""

    robot: str
    state: ShieldState
    speed_override: float = Field(ge=0.0, le=1.0)
    reason: str
    data_stamp: float = 0.0
    valid_until: float  # UNIX s; after this the executor must brake on its own
    plan_t: F64
    plan_q: F64

    @model_validator(mode="after")
    def _check(self) -> "ShieldCommand":
        check_shape("plan_t", self.plan_t, (None,))
        check_shape("plan_q", self.plan_q, (self.plan_t.shape[0], None))
        check_finite("plan_t", self.plan_t)
        check_finite("plan_q", self.plan_q)
        if self.state == "STOP" and self.speed_override != 0.0:
            raise WireError("schema", "STOP needs speed_override 0")
        if self.state == "CONTINUE" and self.speed_override != 1.0:
            raise WireError("schema", "CONTINUE needs speed_override 1")
        return self


class ShieldStatus(Stamped):
    """Why the shield decided as it did, with the geometry and timings behind it."""

    robot: str
    state: ShieldState
    reason: str
    data_age_s: float | None  # now - capture stamp of the occupancy used; None when none
    min_separation_m: float | None  # set-based margin (min distance robot capsules - human sets)
    sp_iso_m: float | None = None  # ISO/TS 15066 protective separation distance S_p
    link_a: F64  # [L, 3] robot capsule segment starts (world frame)
    link_b: F64  # [L, 3]
    link_r: F64  # [L]
    cycle_ms_p50: float
    cycle_ms_p99: float
    counters: dict[str, int]
    humans: list[str] = []
    flags: list[str] = []  # e.g. 'aci_drift'

    @model_validator(mode="after")
    def _check(self) -> "ShieldStatus":
        check_shape("link_a", self.link_a, (None, 3))
        n = self.link_a.shape[0]
        check_shape("link_b", self.link_b, (n, 3))
        check_shape("link_r", self.link_r, (n,))
        for name in ("link_a", "link_b", "link_r"):
            check_finite(name, getattr(self, name))
        if (self.link_r < 0).any():
            raise WireError("schema", "link_r must be >= 0")
        return self


MESSAGE_TYPES: dict[str, type[WireModel]] = {
    m.__name__: m
    for m in (Calibration, Frame, SimTruth, Pose3D, Roster, MotionPrediction, Occupancy, ShieldCommand, ShieldStatus)
}
