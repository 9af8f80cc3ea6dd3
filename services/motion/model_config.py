"""Model configuration (pydantic) of the DCT transformer; saved beside every checkpoint."""
from __future__ import annotations

from pydantic import BaseModel, Field, model_validator


class MotionModelConfig(BaseModel):
    """DCT-Former-S (docs/notes/motion_model.md §3); sizes chosen for ~1 ms CPU batch-1."""

    num_joints: int = Field(13, ge=1, description="J: 13 deployment, 22 literature")
    k_in: int = Field(50, ge=2, description="observed frames at 25 fps")
    k_pred: int = Field(10, ge=1, description="predicted frames (40-400 ms)")
    dct_k: int = Field(25, ge=1, description="DCT coefficients kept (tokens)")
    d_model: int = 64
    heads: int = 4
    ff_dim: int = 128
    blocks: int = 2
    low_tokens: int = Field(10, ge=1, description="tokens 0..low-1 take the low-frequency MLP")
    mlp_hidden: int = 128
    head_token_dim: int = 8
    head_hidden: int = 256
    sigma_min_m: float = Field(0.001, gt=0, description="1 mm floor of predicted std")
    offdiag_bound: float = Field(3.0, gt=0, description="|u_ij| bound -> |ρ| <= 0.95")
    velocity_feature: bool = Field(True, description="add last-frame velocity to every token")
    canonicalize: bool = Field(
        True, description="translate by last hip centre, rotate yaw (world z-up inputs)"
    )
    hip_joints: tuple[int, int] = Field((7, 8), description="(left, right) hip indices")
    nominal_input_sigma_m: float = Field(
        0.007, gt=0, description="input std assumed when no covariance is given (GT inputs)"
    )

    @model_validator(mode="after")
    def _check(self) -> "MotionModelConfig":
        if self.dct_k > self.k_in:
            raise ValueError(f"dct_k={self.dct_k} must be <= k_in={self.k_in}")
        if self.k_pred > self.k_in:
            raise ValueError(f"k_pred={self.k_pred} must be <= k_in={self.k_in} (IDCT readout)")
        if self.low_tokens >= self.dct_k:
            raise ValueError(f"low_tokens={self.low_tokens} must be < dct_k={self.dct_k}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model={self.d_model} not divisible by heads={self.heads}")
        if self.canonicalize and max(self.hip_joints) >= self.num_joints:
            raise ValueError(f"hip_joints={self.hip_joints} out of range for J={self.num_joints}")
        return self


# --------------------------------------------------------------------------- motion service
# (MotionSettings is the runtime configuration of ``python -m services.motion``; the model config
# above belongs to the learned predictor and is saved beside its checkpoints.)

import math as _math  # noqa: E402
from typing import Literal as _Literal  # noqa: E402

from pydantic_settings import BaseSettings, SettingsConfigDict  # noqa: E402

from shared.config import CsvList  # noqa: E402
from shared.reachability import ISO13855_WALKING_SPEED  # noqa: E402


class MotionSettings(BaseSettings):
    """Motion service: Algorithm 1 per person, predictor, ISO 13855 / conformal occupancy.

    Env ``HRC_MOTION_<FIELD>``, flags ``--field-name``. Defaults reproduce the paper (K_I = 50,
    K_P = 10 at 25 Hz, N_req = 3, v_max = 1.6 m/s); deployments should set v_max = 2.0 m/s
    (hand/arm speed, docs/notes/conformal_sets.md §3)."""

    model_config = SettingsConfigDict(env_prefix="HRC_MOTION_", extra="ignore")

    humans: CsvList = Field(default_factory=lambda: ["*"],
                            description="human ids to track; '*' = every id seen on hrc/pose/*/pose3d")
    k_in: int = Field(50, ge=2, description="K_I: pose buffer length (frames)")
    k_pred: int = Field(10, ge=1, description="K_P: predicted steps (frames)")
    rate_hz: float = Field(25.0, gt=0.0, le=1000.0, description="camera / pose3d rate f_cam (Hz)")
    n_req: int = Field(3, ge=1, description="N_req: consecutive valid poses needed to accept a prediction")
    watchdog_periods: float = Field(1.5, ge=1.05, le=10.0,
                                    description="no pose3d for this many periods = OOD tick (then every period)")
    v_max: float = Field(ISO13855_WALKING_SPEED, gt=0.0,
                         description="human speed bound (m/s): 1.6 paper (ISO 13855), 2.0 deployment")
    mode: _Literal["iso13855", "conformal"] = Field("iso13855", description="occupancy set construction")
    predictor: str = Field("constant_velocity",
                           description="'constant_velocity', 'learned' or 'package.module:factory'")
    model_path: str = Field("", description="learned predictor checkpoint (empty: its default)")
    calibration_path: str = Field("", description="conformal calibration artefact (mode=conformal)")
    cv_window: int = Field(2, ge=2, description="constant velocity: poses in the least-squares window")
    cv_accel_psd: float = Field(0.5, ge=0.0,
                                description="constant velocity: white-acceleration PSD q (m^2/s^3)")
    meas_chi2_level: float = Field(0.99, gt=0.0, lt=1.0,
                                   description="measurement radius sqrt(chi2_3(level) lambda_max(cov))")
    meas_radius_min_m: float = Field(0.005, ge=0.0, description="floor of the measurement radius (m)")
    max_joint_var_m2: float = Field(1.0, gt=0.0,
                                    description="a pose with a joint variance above this is OOD (m^2)")
    max_pose_age_s: float = Field(0.2, gt=0.0, description="pose3d older than this (capture stamp) = stale")
    max_anchor_age_s: float = Field(1.0, gt=0.0,
                                    description="ISO sets anchored on an older valid pose are invalid (s)")
    slu: str = Field("", description="SLU_mot scorer 'package.module:factory' (empty: none, always ID)")
    tau_mot: float = Field(_math.inf, description="SLU_mot threshold tau_mot (score <= tau is ID)")
    queue: int = Field(64, ge=1, description="pose3d inbox queue length")
    stats_every_s: float = Field(5.0, gt=0.0, description="log rates and latency this often (s)")

    @model_validator(mode="after")
    def _check_motion(self) -> "MotionSettings":
        if self.n_req > self.k_in:
            raise ValueError(f"n_req={self.n_req} must be <= k_in={self.k_in}")
        if self.cv_window > self.k_in:
            raise ValueError(f"cv_window={self.cv_window} must be <= k_in={self.k_in}")
        if self.mode == "conformal" and not self.calibration_path:
            raise ValueError("mode=conformal needs calibration_path (a conformal calibration artefact)")
        if not self.humans:
            raise ValueError("humans must name at least one id or '*'")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def watchdog_s(self) -> float:
        return self.watchdog_periods / self.rate_hz
