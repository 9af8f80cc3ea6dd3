"""Copy the best stage-1 and final-stage checkpoints into models/ (weights + config only).

``python -m services.motion.training.ship --profile deployment`` ->
models/motion_deployment_j13_stage1.pt and models/motion_deployment_j13.pt (final);
``--profile literature`` -> models/motion_literature_j22{_stage1,}.pt; ``--profile sentinel`` (one
stage) -> models/motion_sentinel_j13.pt. Updates models/SHA256SUMS.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch

from services.motion.training.config import profile
from services.motion.training.loop import DEFAULT_RUN_DIR, REPO_ROOT, stage_dir
from shared.artefacts import update_manifest

log = logging.getLogger(__name__)
MODELS_DIR = REPO_ROOT / "models"


def shipped_name(prof: str, joints: int, stage1: bool) -> str:
    return f"motion_{prof}_j{joints}{'_stage1' if stage1 else ''}.pt"


def ship(prof_name: str, run_dir: Path = DEFAULT_RUN_DIR, models_dir: Path = MODELS_DIR) -> list[Path]:
    prof = profile(prof_name)
    models_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    # a one-stage profile (sentinel) ships one file: its stage 1 is its final model
    shipped = ((1, True), (prof.final_stage, False)) if prof.final_stage != 1 else ((1, False),)
    for stage, is_stage1 in shipped:
        src = stage_dir(run_dir, prof_name, stage) / "best.pt"
        ck = torch.load(src, map_location="cpu", weights_only=False)
        cfg = json.loads((src.parent / "config.json").read_text())
        result = json.loads((src.parent / "result.json").read_text())
        dst = models_dir / shipped_name(prof_name, prof.model.num_joints, is_stage1)
        torch.save({"model": ck["model"], "model_config": ck["model_config"], "profile": prof_name,
                    "stage": stage, "train_config": cfg, "validation": result}, dst)
        written.append(dst)
        log.info("shipped %s -> %s", src, dst)
    update_manifest(written)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--profile", default="deployment", choices=["deployment", "literature", "sentinel"])
    parser.add_argument("--run-dir", type=Path, default=DEFAULT_RUN_DIR)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    ship(args.profile, args.run_dir)


if __name__ == "__main__":
    main()
