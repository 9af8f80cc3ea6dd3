"""Settings of the pose2d service (env ``HRC_POSE2D_<FIELD>``, flags ``--field-name``)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.pose2d.single_view import GuardZone
from shared.config import CsvList

EVENT_TYPES = ("sim_occlusion", "missing_person", "lr_swap")


class Pose2DSettings(BaseSettings):
    """pose2d: 2D detection per view, stereo triangulation with covariance, publishes pose3d."""

    model_config = SettingsConfigDict(env_prefix="HRC_POSE2D_", extra="ignore")

    backend: Literal["sim", "yolo"] = Field(
        "sim", description="2D detector: 'sim' = simulated detector on simulator truth; 'yolo' = YOLO26-pose on "
        "the camera frames (needs the optional .venv-yolo install, see requirements-yolo.txt)")
    cams: CsvList = Field(default_factory=list,
                          description="the two camera ids to triangulate from; empty: the first two of the calibration")
    # ---- simulated detector (notes §3.5); every output is tagged source='simulated'
    seed: int = Field(0, description="seed of the simulated noise and OOD events")
    alpha: float = Field(0.5, gt=0, le=5, description="noise scale: sigma_j = kappa_j * sqrt(box area) * alpha")
    frame_log_sigma: float = Field(0.25, ge=0, le=2, description="std of the per-frame log-normal sigma multiplier")
    noise: Literal["gaussian", "laplace", "student_t"] = Field("gaussian", description="unit-variance residual law")
    offset_std_m: float = Field(0.025, ge=0, le=0.2,
                                description="per-subject, per-joint 3D offset projected into both views (true cross-view correlation)")
    offset_frame_std_m: float = Field(0.01, ge=0, le=0.2, description="per-frame 3D offset shared by both views")
    sigma_miscal: float = Field(1.0, gt=0, le=10, description="reported sigma = true sigma * this (1: calibrated)")
    ood_rate: float = Field(0.05, ge=0, lt=0.5, description="fraction of frames in a simulated OOD event (paper eps_OOD = 0.05)")
    event_frames_min: int = Field(3, ge=1, description="shortest OOD event (frames)")
    event_frames_max: int = Field(12, ge=1, description="longest OOD event (frames)")
    event_types: CsvList = Field(default_factory=lambda: list(EVENT_TYPES), description="OOD events drawn uniformly")
    occlusion_px_min: float = Field(30.0, ge=0, description="occluder displacement, smallest (px)")
    occlusion_px_max: float = Field(100.0, ge=0, description="occluder displacement, largest (px)")
    occlusion_sigma_factor: float = Field(0.5, gt=0, le=1,
                                          description="reported sigma of occluded joints = nominal * this (over-confident)")
    box_margin: float = Field(0.1, ge=0, le=1, description="person box = joint box grown by this fraction per side")
    # ---- YOLO26-pose backend (images only; notes §2.3)
    weights: str = Field("", description="YOLO26-pose checkpoint (local path; 'yolo26n-pose.pt' downloads it "
                         "where internet is reachable)")
    device: str = Field("auto", description="torch device: 'auto' (CUDA when present), 'cpu', 'cuda:0', ...")
    imgsz: int = Field(640, ge=32, le=4096, description="letterbox long side (px), multiple of 32")
    conf: float = Field(0.25, ge=0, le=1, description="person confidence threshold")
    iou: float = Field(0.7, gt=0, le=1, description="NMS IoU threshold (one-to-many branch)")
    nms_free: bool = Field(False, description="use the one-to-one (NMS-free) branch instead of one-to-many + NMS")
    max_det: int = Field(20, ge=1, le=300, description="most people per image")
    slu_2d_basis: str = Field("", description="SLU_2D basis (python -m services.pose2d.slu_2d build; its calibrated "
                              "<stem>_tau.json must sit beside it): with backend='yolo' every detection gets an SLU_2D "
                              "score and a view scoring above tau is OOD ('slu_2d'); empty: no score")
    # ---- image health (image backends; view_health.py): a view that cannot show a person is blind
    view_min_contrast: float = Field(2.5, ge=0, le=255, description="a view whose grey image, averaged down to "
                                     "20x15, has a std below this (grey levels) is blind ('low_contrast': covered, "
                                     "dark, glare); 0: no check")
    view_frozen_frames: int = Field(3, ge=0, description="a view whose image is byte-identical this many captures in "
                                    "a row is blind ('frozen'; simulated frames exempt); 0: no check, 1 is refused")
    view_reference_dir: str = Field("", description="directory of reference images <cam>.png (the empty cell "
                                    "in working light; python -m services.pose2d.view_health --save-frames DIR): a "
                                    "view that lost the structure of more than view_max_occluded of it is blind "
                                    "('occluded'); empty: no check")
    view_max_occluded: float = Field(0.3, ge=0, le=1, description="share of a reference's structured blocks a "
                                     "view may lose before it counts as occluded")
    # ---- several people (association across views, tracking across frames)
    multi_person: bool = Field(True, description="associate and track several people (ids prefix+n); off: "
                               "the best person per view, published under the simulator's human id")
    assoc_gate: float = Field(0.15, gt=0, le=2, description="cross-view gate: median epipolar distance / person size")
    lr_check: bool = Field(True, description="when a pair passes the gate both as detected and with one view's "
                           "left/right exchanged, decide (left_right.py) and publish OOD lr_ambiguous if nothing "
                           "settles it; off: as detected unless only the mirrored labelling passes")
    lr_reference_max_age_s: float = Field(0.2, gt=0, le=2, description="a track's last valid pose settles the "
                                          "labelling only if at most this old")
    track_gate_m: float = Field(0.5, gt=0, le=5, description="3D gate round a track's predicted centroid (m)")
    track_gate_speed_mps: float = Field(2.5, ge=0, le=10,
                                        description="the gate grows by this times the time since last seen (m/s)")
    track_expire_s: float = Field(1.0, gt=0, le=30,
                                  description="a track unseen this long is dropped (its id publishes OOD until then, so "
                                  "the shield stops): how long a person neither camera sees any more holds the robot")
    single_view_guard: bool = Field(True, description="a person seen in one view only whom no track explains gets "
                                    "a provisional id publishing OOD 'single_view' (the shield stops) until both "
                                    "views see them; off: such a person is not published")
    single_view_zone: str = Field("", description="guard zone 'xmin ymin zmin xmax ymax zmax' (m, world): only a "
                                  "one-view person whose viewing ray crosses it starts a provisional id; empty: "
                                  "everywhere")
    track_prefix: str = Field("h", pattern=r"^[A-Za-z0-9_\-.]+$", description="prefix of tracked human ids")
    group_wait_s: float = Field(0.02, ge=0, le=1,
                                description="sim backend: wait this long for every person's truth of a tick")
    # ---- triangulation
    cross_view: Literal["calibrate", "fixed", "artefact"] = Field(
        "calibrate", description="'calibrate': scale factors + cross-view correlation from the first "
        "calibrate_frames non-OOD frames against truth (sim backend); 'fixed': cross_corr_u/v; 'artefact': "
        "the JSON at uncertainty_path (python -m tools.pose2d_uncertainty makes it)")
    uncertainty_path: str = Field("models/pose2d_uncertainty_sim.json",
                                  description="uncertainty calibration artefact (cross_view='artefact')")
    calibrate_frames: int = Field(100, ge=10, description="frames of the cross-view calibration set")
    cross_corr_u: float = Field(0.0, ge=-0.99, le=0.99, description="cross-view correlation of u (fixed / until calibrated)")
    cross_corr_v: float = Field(0.0, ge=-0.99, le=0.99, description="cross-view correlation of v (fixed / until calibrated)")
    eps_m: float = Field(0.01, ge=0, le=0.5, description="isotropic std added to every 3D covariance (m)")
    min_confidence: float = Field(0.3, ge=0, le=1, description="a joint below this in either view makes the pose OOD")
    view_disagreement_chi2: float = Field(30.0, ge=0, description="a confident joint whose epipolar chi-square "
                                          "(1 dof, under the calibrated 2D covariances) exceeds this makes the pose "
                                          "OOD views_disagree (30: a 5.5-sigma disagreement, 4e-8 per joint for "
                                          "Gaussian noise); 0: no check")
    max_abs_m: float = Field(10.0, gt=0, description="|X| beyond this (m): triangulation failed")
    max_std_m: float = Field(0.5, gt=0, description="a 3D std above this (m): triangulation failed")
    # ---- runtime
    stale_s: float = Field(0.5, gt=0, description="inputs older than this (capture stamp) are rejected as stale")
    calibration_timeout_s: float = Field(0.0, ge=0, description="give up waiting for the calibration (0: wait forever)")
    calibration_retry_s: float = Field(1.0, gt=0, description="period of calibration queries")
    log_every_s: float = Field(10.0, gt=0, description="period of the counters/timing log line")

    @model_validator(mode="after")
    def _check(self) -> "Pose2DSettings":
        if self.event_frames_min > self.event_frames_max:
            raise ValueError(f"event_frames_min={self.event_frames_min} > event_frames_max={self.event_frames_max}")
        if self.occlusion_px_min > self.occlusion_px_max:
            raise ValueError(f"occlusion_px_min={self.occlusion_px_min} > occlusion_px_max={self.occlusion_px_max}")
        bad = [e for e in self.event_types if e not in EVENT_TYPES]
        if bad:
            raise ValueError(f"event_types {bad} unknown; choose from {EVENT_TYPES}")
        if self.ood_rate > 0 and not self.event_types:
            raise ValueError("ood_rate > 0 needs at least one event type")
        if self.backend == "yolo" and self.cross_view == "calibrate":
            raise ValueError("cross_view='calibrate' needs simulator truth; with backend='yolo' use 'artefact' or 'fixed'")
        if self.slu_2d_basis and self.backend != "yolo":
            raise ValueError("slu_2d_basis scores YOLO26-pose detections: it needs backend='yolo' (the simulated "
                             "backend draws its own OOD events)")
        if self.view_frozen_frames == 1:
            raise ValueError("view_frozen_frames=1 would call every image frozen: use 0 (off) or >= 2")
        GuardZone.parse(self.single_view_zone)  # refuse a malformed zone at start
        if self.cams and len(self.cams) != 2:
            raise ValueError(f"cams={self.cams}: stereo triangulation takes exactly two cameras")
        return self
