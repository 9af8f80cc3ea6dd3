"""Motion *service* settings (MotionSettings, env ``HRC_MOTION_<FIELD>``, flags ``--field-name``).

NOTE for developers: the learned model's architecture config lives in
services/motion/model_config.py (MotionModelConfig); this file is the service's runtime config.
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.config import CsvList

_MODELS = Path(__file__).resolve().parents[2] / "models"
DEFAULT_MODEL = _MODELS / "motion_deployment_j13.pt"
# Session-level max-score sets: the plain max-score quantile under-covered the test subject (S5 per
# window 98.80 %); the session one holds for its balls alone (99.52 % per window on S5, estimated and GT
# inputs). The service's ISO cap (iso_cap, on) takes the ISO ball where smaller: 90.9 % (estimated) /
# 84.7 % (GT) per window, about ISO 13855's own (bench/results/conformal*.json, rows iso_capped_*).
# bench-shield: one contact at speed, sprint_2.5 seed 4 (2.5 m/s outruns v_max 2.0), capped or not.
DEFAULT_CALIBRATION = _MODELS / "calibration_motion_deployment_j13_maxscore_session_eps0.01_estinputs.json"
DEFAULT_SLU_BASIS = _MODELS / "slu_mot.pt"  # SLU_mot's basis for DEFAULT_MODEL (services/motion/slu_motion.py)
from shared.reachability import DEPLOYMENT_SPEED


class MotionSettings(BaseSettings):
    """Motion service: Algorithm 1 per person, predictor, ISO 13855 / conformal occupancy.

    Defaults reproduce the paper (K_I = 50, K_P = 10 at 25 Hz, N_req = 3, v_max = 1.6 m/s, ISO
    13855 walking speed); deployments should set v_max = 2.0 m/s (hand/arm speed,
    docs/notes/conformal_sets.md §3)."""

    model_config = SettingsConfigDict(env_prefix="HRC_MOTION_", extra="ignore")

    humans: CsvList = Field(default_factory=lambda: ["*"],
                            description="human ids to track; '*' = every id seen on hrc/pose/*/pose3d (a fixed "
                                        "list ignores the others, and a shield stops for a person pose2d's roster "
                                        "names that has no sets)")
    k_in: int = Field(50, ge=2, description="K_I: pose buffer length (frames)")
    k_pred: int = Field(10, ge=1, description="K_P: predicted steps (frames)")
    rate_hz: float = Field(25.0, gt=0.0, le=1000.0, description="camera / pose3d rate f_cam (Hz)")
    n_req: int = Field(3, ge=1, description="N_req: consecutive valid poses needed to accept a prediction")
    watchdog_periods: float = Field(1.5, ge=1.05, le=10.0,
                                    description="no pose3d for this many periods = OOD tick (then every period)")
    v_max: float = Field(DEPLOYMENT_SPEED, gt=0.0,
                         description="human speed bound (m/s): 2.0 deployment default (hand/arm speed); "
                                     "1.6 (ISO 13855 walking) reproduces the paper's tables")
    mode: Literal["iso13855", "conformal"] = Field("conformal", description="occupancy set construction")
    predictor: str = Field("learned",
                           description="'learned' (models/motion_deployment_j13.pt), 'constant_velocity' "
                                       "or 'package.module:factory'")
    model_path: str = Field(str(DEFAULT_MODEL), description="learned predictor checkpoint")
    calibration_path: str = Field(str(DEFAULT_CALIBRATION),
                                  description="conformal calibration artefact (mode=conformal); the default is "
                                              "the joint (max-score, session-level) calibration at eps 0.01 of "
                                              "the shipped model on estimated inputs (what the service sees)")
    cv_window: int = Field(2, ge=2, description="constant velocity: poses in the least-squares window")
    cv_accel_psd: float = Field(0.5, ge=0.0,
                                description="constant velocity: white-acceleration PSD q (m^2/s^3)")
    meas_chi2_level: float = Field(0.99, gt=0.0, lt=1.0,
                                   description="measurement radius sqrt(chi2_3(level) lambda_max(cov))")
    meas_radius_min_m: float = Field(0.005, ge=0.0, description="floor of the measurement radius (m)")
    iso_cap: bool = Field(True, description="conformal: take the ISO 13855 ball where it is smaller than the "
                                            "conformal one; without it the huge balls of uncertain predictions "
                                            "stop the robot for a person metres away, with it the window "
                                            "coverage also needs the speed bound v_max, which fast limbs break "
                                            "(make bench-conformal: iso_capped_* rows)")
    max_joint_var_m2: float = Field(1.0, gt=0.0,
                                    description="a pose with a joint variance above this is OOD (m^2)")
    max_pose_age_s: float = Field(0.2, gt=0.0, description="pose3d older than this (capture stamp) = stale")
    track_expire_s: float = Field(3.0, gt=0.0,
                                  description="a person seen via '*' with no pose3d at all (valid or OOD) for this "
                                              "long is deleted (occupancy key DELETE); one still reported OOD keeps "
                                              "its key with invalid sets; must exceed max_anchor_age_s so the sets "
                                              "went invalid (robot stopped) first")
    max_anchor_age_s: float = Field(1.0, gt=0.0,
                                    description="ISO sets anchored on an older valid pose are invalid (s)")
    slu: str = Field("services.motion.slu_motion:slu_from_settings",
                     description="SLU_mot scorer 'package.module:factory' (Algorithm 1 line 14, every tick); "
                                 "empty: none, every input counts as in distribution")
    slu_artefact: str = Field("", description="SLU_mot basis artefact (empty: models/slu_mot.pt); its calibrated "
                                              "tau is the sibling <stem>_tau.json")
    slu_tau: str = Field("", description="tau_mot artefact (empty: the basis's sibling <stem>_tau.json, calibrated on "
                                         "the training's simulated inputs); the launcher sets "
                                         "models/slu_mot_tau_simchain.json for the simulated pipeline "
                                         "(services/motion/chain_calibration.py)")
    slu_model: str = Field("", description="network SLU_mot linearises (empty: model_path, the predictor itself, "
                                           "as the paper); models/motion_sentinel_j13.pt with slu_artefact "
                                           "models/slu_sentinel.pt: the GT-trained twin, which reacts more to "
                                           "time-shuffled windows (models/README.md); the artefact must be "
                                           "built for this network")
    tau_mot: float | None = Field(None, description="SLU_mot threshold (score <= tau is ID); empty: the "
                                                    "scorer's calibrated tau artefact (never hand-set)")
    hold_last_pose: bool = Field(True, description="DEVIATION from Algorithm 1 line 10 (pipeline.py): a NaN M[0] "
                                                   "is replaced by the last finite pose of H, cov hold_cov_m2 I, v=0; "
                                                   "false = the paper's strict NaN")
    hold_cov_m2: float = Field(1.0, gt=0.0, description="covariance (m^2 per axis) of a held pose in H")
    aci_monitor: bool = Field(True, description="online conformal monitor (services/motion/aci.py): scores the "
                                                "published conformal sets against the poses measured later; its "
                                                "drift flag goes out as Occupancy.flags 'aci_drift' (advisory: it "
                                                "never changes a set)")
    aci_window: int = Field(1000, ge=20, description="aci monitor: completed predictions in its miss-rate window")
    queue: int = Field(64, ge=1, description="pose3d inbox queue length")
    stats_every_s: float = Field(5.0, gt=0.0, description="log rates and latency this often (s)")

    @model_validator(mode="after")
    def _check(self) -> "MotionSettings":
        if self.n_req > self.k_in:
            raise ValueError(f"n_req={self.n_req} must be <= k_in={self.k_in}")
        if self.cv_window > self.k_in:
            raise ValueError(f"cv_window={self.cv_window} must be <= k_in={self.k_in}")
        if self.mode == "conformal" and not self.calibration_path:
            raise ValueError("mode=conformal needs calibration_path (a conformal calibration artefact)")
        if self.track_expire_s <= self.max_anchor_age_s:
            raise ValueError(f"track_expire_s={self.track_expire_s} must exceed max_anchor_age_s={self.max_anchor_age_s}")
        if self.aci_window < self.k_pred:
            raise ValueError(f"aci_window={self.aci_window} must be >= k_pred={self.k_pred}")
        if not self.humans:
            raise ValueError("humans must name at least one id or '*'")
        if self.slu:
            mod, _, attr = self.slu.partition(":")
            if not mod or not attr or importlib.util.find_spec(mod) is None:
                raise ValueError(f"slu={self.slu!r} is not an importable 'package.module:factory'")
        if self.tau_mot is not None and not math.isfinite(self.tau_mot):
            raise ValueError(f"tau_mot={self.tau_mot} must be finite (leave it empty to use the calibrated artefact)")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def watchdog_s(self) -> float:
        return self.watchdog_periods / self.rate_hz
