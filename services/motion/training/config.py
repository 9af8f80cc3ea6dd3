"""Training configuration: one pydantic model per stage, stages as data, two profiles.

Profiles: ``deployment`` (J=13, world coordinates; stages 1-4), ``literature`` (J=22, root
removed; stages 1-3) and ``sentinel`` (the deployment protocol, stage 1 on GT inputs only: a twin
network whose SLU score reacts to a time-shuffled window; it never predicts, docs/motion_model.md). Steps/batches sized for the 2-core CPU (motion_model.md §3); both profiles
train on two threads (HRC_TORCH_THREADS). The machine is shared, and under load throughput halves, so
every stage also has a wall-clock budget: the LR/λ schedules run on progress
p = max(step/steps, minutes/budget) and the stage ends at p = 1. On a quiet machine the step
count binds (bit-reproducible); under contention the budget binds (fewer, annealed steps).
"""
from __future__ import annotations

import os
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from services.motion.model_config import MotionModelConfig


class StageConfig(BaseModel):
    """One training stage: what trains, which loss, how long."""

    number: int
    description: str
    trains: Literal["backbone", "head", "all"]
    init_from_stage: int | None = Field(None, description="start from this stage's best checkpoint")
    steps: int = Field(ge=1)
    batch_size: int = 256
    lr: float = 1e-3
    lr_final: float = 1e-5
    warmup_steps: int = 300
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    # Loss = nll_weight·NLL(m) + λ·pose; λ linear in progress from pose_weight_start to _end.
    nll_weight: float = 0.0
    pose_loss: Literal["mpjpe_m", "l1_mm"] = "mpjpe_m"
    pose_weight_start: float = 1.0
    pose_weight_end: float = 1.0
    velocity_weight: float = Field(1.0, description="siMLPe velocity loss (same unit as pose)")
    estimated_input_fraction: float = Field(0.0, ge=0.0, le=1.0)
    init_head_from_errors: bool = Field(False, description="σ bias = current RMS error")
    select_by: Literal["mpjpe", "nll"] = "mpjpe"
    max_mpjpe_increase: float = Field(0.05, description="nll selection: allowed MPJPE rise")
    eval_every: int = 500
    time_budget_minutes: float = Field(
        30.0, gt=0, description="schedule progress = max(step/steps, minutes/budget)"
    )

    @model_validator(mode="after")
    def _check(self) -> "StageConfig":
        if self.trains == "head" and self.nll_weight <= 0:
            raise ValueError(f"stage {self.number}: trains=head needs nll_weight > 0")
        if self.trains == "backbone" and self.nll_weight > 0:
            raise ValueError(f"stage {self.number}: head is frozen, nll_weight must be 0")
        return self


class AugmentConfig(BaseModel):
    time_reversal_p: float = 0.5
    mirror_p: float = 0.0
    scale_range: tuple[float, float] = (1.0, 1.0)


class ProfileConfig(BaseModel):
    name: Literal["literature", "deployment", "sentinel"]
    protocol: Literal["literature", "deployment"] = Field(description="data protocol (windows.load_sequences)")
    model: MotionModelConfig
    train_subjects: tuple[str, ...] = ("S1", "S6", "S7", "S8", "S9")
    valid_subjects: tuple[str, ...] = ("S11",)
    phases: tuple[int, ...] = (0, 1)
    augment: AugmentConfig = AugmentConfig()
    valid_windows: int = 4096
    seed: int = 420
    stages: dict[int, StageConfig]
    final_stage: int
    threads: int = Field(default_factory=lambda: int(os.environ.get("HRC_TORCH_THREADS", "1")))


def _stages(
    with_stage4: bool, stage1_steps: int, stage1_minutes: float, tail_minutes: tuple[float, float],
    stage1_lr: float = 1e-3, stage1_batch: int = 256, stage1_eval_every: int = 500,
    stage1_estimated_fraction: float = 0.0, stage3_estimated_fraction: float = 0.0,
) -> dict[int, StageConfig]:
    def inputs(fraction: float) -> str:
        return "GT inputs" if fraction == 0 else f"{fraction:.0%} of each batch estimated inputs"

    stages = {
        1: StageConfig(
            number=1,
            description=f"deterministic base predictor: MPJPE + velocity loss, {inputs(stage1_estimated_fraction)}",
            trains="backbone", steps=stage1_steps, lr=stage1_lr, batch_size=stage1_batch, warmup_steps=300,
            eval_every=stage1_eval_every, time_budget_minutes=stage1_minutes,
            estimated_input_fraction=stage1_estimated_fraction,
        ),
        2: StageConfig(
            number=2, description="uncertainty head only (backbone frozen), Gaussian NLL",
            trains="head", init_from_stage=1, steps=1500, lr=1e-3, warmup_steps=100,
            nll_weight=1.0, pose_weight_start=0.0, pose_weight_end=0.0, velocity_weight=0.0,
            init_head_from_errors=True, select_by="nll", eval_every=250,
            time_budget_minutes=tail_minutes[0],
        ),
        3: StageConfig(
            number=3,
            description=f"end to end, NLL + λ·L1(mm), λ 1 -> 0.1, {inputs(stage3_estimated_fraction)}",
            trains="all", init_from_stage=2, steps=1500, lr=2e-4, warmup_steps=100,
            nll_weight=1.0, pose_loss="l1_mm", pose_weight_start=1.0, pose_weight_end=0.1,
            velocity_weight=0.0, estimated_input_fraction=stage3_estimated_fraction,
            select_by="nll", eval_every=250,
            time_budget_minutes=tail_minutes[1],
        ),
    }
    if with_stage4:
        stages[4] = StageConfig(
            number=4, description="fine-tune on estimated inputs with covariances (half of batch)",
            trains="all", init_from_stage=3, steps=1500, lr=1e-4, warmup_steps=100,
            nll_weight=1.0, pose_loss="l1_mm", pose_weight_start=0.1, pose_weight_end=0.1,
            velocity_weight=0.0, estimated_input_fraction=0.5, select_by="nll", eval_every=250,
            time_budget_minutes=8.0,
        )
    return stages


def profile(name: str) -> ProfileConfig:
    """The named training profile (config data; the loop is the same for all)."""
    if name == "deployment":
        return ProfileConfig(
            name="deployment", protocol="deployment",
            # embed_norm=True kept (the embed_norm=False retrain is in docs/motion_model.md). The
            # literature profile's velocity ramp + readout offset make a sharp model that is not robust
            # to triangulated inputs when stage 1 sees GT only (S11 estimated-input MPJPE 111.6 mm);
            # with half of each stage-1 and stage-3 batch through the estimated-input simulation
            # (which halves the step rate: 13,000 x 128 in the 26-min budget on two threads) it is
            # both sharper and more robust than the previous GT-only model (S11 final 26.5 / 60.3 mm
            # GT / estimated against 30.5 / 67.1; docs/motion_model.md).
            model=MotionModelConfig(num_joints=13, canonicalize=True, hip_joints=(7, 8),
                                    velocity_residual=True, readout_offset=2),
            augment=AugmentConfig(time_reversal_p=0.5, mirror_p=0.5, scale_range=(0.92, 1.08)),
            stages=_stages(True, stage1_steps=13000, stage1_minutes=26.0, tail_minutes=(6.0, 8.0),
                           stage1_lr=2e-3, stage1_batch=128, stage1_eval_every=1000,
                           stage1_estimated_fraction=0.5, stage3_estimated_fraction=0.5),
            final_stage=4,
            threads=int(os.environ.get("HRC_TORCH_THREADS", "2")),
        )
    if name == "literature":
        return ProfileConfig(
            name="literature", protocol="literature",
            # embed_norm=False: A/B on this CPU (1,200 steps, S11 val, 22 joints, one thread each):
            # 13.3 / 63.4 mm at 80 / 400 ms against 16.3 / 67.0 with embed_norm=True (same speed);
            # dct_k=50 instead of 25 was worse (17.2 / 68.2) and 1.7x slower per step.
            # velocity_residual + readout_offset=2: 1,200-step A/B on S11 (same seed, one thread):
            # 6.3 / 11.6 / 25.0 / 50.6 / 61.6 mm at 40 / 80 / 160 / 320 / 400 ms against 8.1 / 13.3 /
            # 26.3 / 51.9 / 63.4 without (offset 2 alone 12.5 at 80 ms; offset 4 13.0; ramp alone 12.0).
            model=MotionModelConfig(num_joints=22, canonicalize=False, embed_norm=False,
                                    velocity_residual=True, readout_offset=2),
            # Stage 1 is compute-bound on this CPU (4x the steps: -7 % at 80 ms on S11), so it uses
            # both cores (1.6x the samples/s) and the more sample-efficient lr 2e-3 / batch 128:
            # 8-min A/B on S11 (one thread each, same seed): 10.46 / 56.88 mm at 80 / 400 ms against
            # 10.84 / 58.63 with lr 1e-3 / batch 256 (lr 2e-3 alone 10.47 / 57.41; batch 128 alone
            # 10.57 / 57.75; d_model 128 10.78 / 58.32). 44,000 steps x 128 fit the 36-min budget at
            # ~22-27 steps/s on two threads (29.5 min, 2026-12-17).
            augment=AugmentConfig(time_reversal_p=0.5),
            stages=_stages(False, stage1_steps=44000, stage1_minutes=36.0, tail_minutes=(4.0, 5.0),
                           stage1_lr=2e-3, stage1_batch=128, stage1_eval_every=1000),
            final_stage=3,
            threads=int(os.environ.get("HRC_TORCH_THREADS", "2")),
        )
    if name == "sentinel":
        # The deployment profile's stage 1 with embed_norm=False and GT inputs only: of the stage-1
        # variants tried (docs/motion_model.md, the 2x2), the only one whose readout SLU separates
        # time-shuffled S11 windows well (AUROC 0.932 vs 0.915 for the shipped stage 1). Not robust to
        # triangulated inputs (116 mm on estimated S11 windows), so it never predicts: it only feeds
        # the optional SLU sentinel of the motion service (slu_motion.py).
        dep = profile("deployment")
        stage1 = dep.stages[1].model_copy(update={
            "estimated_input_fraction": 0.0,
            "description": "deterministic base predictor: MPJPE + velocity loss, GT inputs"})
        return dep.model_copy(update={"name": "sentinel", "model": dep.model.model_copy(update={"embed_norm": False}),
                                      "stages": {1: stage1}, "final_stage": 1})
    raise ValueError(f"unknown profile {name!r}; use 'deployment', 'literature' or 'sentinel'")


def with_model_options(prof: ProfileConfig, options: dict[str, str]) -> ProfileConfig:
    """The profile with some model-config fields replaced (``--model-option embed_norm=false``), validated
    like the config itself; for documented A/B experiments, not for shipping a profile nobody can name."""
    unknown = sorted(set(options) - set(MotionModelConfig.model_fields))
    if unknown:
        raise ValueError(f"unknown model option(s) {unknown}; known: {sorted(MotionModelConfig.model_fields)}")
    model = MotionModelConfig.model_validate({**prof.model.model_dump(), **options})
    return prof.model_copy(update={"model": model})
