"""The learned motion predictor (Predictor protocol) backed by a shipped checkpoint.

``load_predictor()`` gives the deployment model (J = 13, world frame = robot base frame,
metres, z up) with canonicalisation around the last hip centre and yaw inside the exported
module; inference runs a frozen TorchScript graph on one thread.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch

from services.motion.model import DCTFormer, WorldPredictor
from services.motion.model_config import MotionModelConfig

log = logging.getLogger(__name__)
REPO_ROOT = Path(__file__).resolve().parents[2]
MODELS_DIR = REPO_ROOT / "models"
DEFAULT_MODEL_PATH = MODELS_DIR / "motion_deployment_j13.pt"
LITERATURE_MODEL_PATH = MODELS_DIR / "motion_literature_j22.pt"


class ModelInputError(ValueError):
    """Input poses/covariances have the wrong shape or are not finite."""


def load_model(path: str | os.PathLike[str] = DEFAULT_MODEL_PATH) -> DCTFormer:
    """The eval-mode DCTFormer stored in a shipped (or training) checkpoint."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)  # tensors and plain data only
    model = DCTFormer(MotionModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def export_torchscript(model: DCTFormer) -> torch.jit.ScriptModule:
    """Frozen TorchScript of the world-frame wrapper (parity: tests/motion/test_export.py)."""
    return torch.jit.freeze(torch.jit.script(WorldPredictor(model).eval()))


class LearnedPredictor:
    """Predictor protocol implementation: predict(poses[K_I,J,3], covs|None) -> (μ, Σ) float64."""

    dt: float = 0.04

    def __init__(self, model: DCTFormer, name: str = "dct_former", torchscript: bool = True) -> None:
        self.model = model.eval()
        cfg = model.cfg
        self.cfg = cfg
        self.name = name
        self.k_in = cfg.k_in
        self.k_pred = cfg.k_pred
        self.num_joints = cfg.num_joints
        self._module = export_torchscript(model) if torchscript else WorldPredictor(model).eval()
        sig2 = cfg.nominal_input_sigma_m**2
        self._nominal = torch.eye(3).mul(sig2).expand(1, cfg.k_in, cfg.num_joints, 3, 3).contiguous()
        self._valid = torch.ones(1, cfg.k_in)

    def predict_batch(
        self, poses: np.ndarray, covs: np.ndarray | None = None, valid: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Batched: poses [B,K_I,J,3], covs [B,K_I,J,3,3] | None -> μ [B,K_P,J,3], Σ [B,K_P,J,3,3]."""
        p = torch.as_tensor(np.asarray(poses, dtype=np.float32))
        b = p.shape[0]
        c = (self._nominal.expand(b, -1, -1, -1, -1) if covs is None
             else torch.as_tensor(np.asarray(covs, dtype=np.float32)))
        v = self._valid.expand(b, -1) if valid is None else torch.as_tensor(np.asarray(valid, np.float32))
        with torch.inference_mode():
            mean, sig = self._module(p, c, v)
        return mean.numpy().astype(np.float64), sig.numpy().astype(np.float64)

    def predict(self, poses: np.ndarray, covs: np.ndarray | None,
                valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One window: metres, world frame; returns (means [K_P,J,3], covs [K_P,J,3,3]) float64. ``valid``:
        the frames' validity flags, as in training and calibration (held frames 0), None = all valid."""
        shape = (self.k_in, self.num_joints, 3)
        if poses.shape != shape:
            raise ModelInputError(f"poses must be {shape}, got {poses.shape}")
        if not np.isfinite(poses).all():
            raise ModelInputError("poses contain NaN/Inf")
        if covs is not None:
            if covs.shape != shape + (3,):
                raise ModelInputError(f"covs must be {shape + (3,)}, got {covs.shape}")
            if not np.isfinite(covs).all():
                raise ModelInputError("covs contain NaN/Inf")
            covs = covs[None]
        if valid is not None and np.shape(valid) != (self.k_in,):
            raise ModelInputError(f"valid must be ({self.k_in},), got {np.shape(valid)}")
        mean, sig = self.predict_batch(poses[None], covs, None if valid is None else np.asarray(valid)[None])
        return mean[0], sig[0]


def load_predictor(
    path: str | os.PathLike[str] | None = None, torchscript: bool = True
) -> LearnedPredictor:
    """The motion service's default predictor: ``models/motion_deployment_j13.pt``.

    ``path`` may also come from env var ``HRC_MOTION_MODEL_PATH``.
    """
    torch.set_num_threads(int(os.environ.get("HRC_TORCH_THREADS", "1")))
    chosen = Path(path or os.environ.get("HRC_MOTION_MODEL_PATH") or DEFAULT_MODEL_PATH)
    if not chosen.is_file():
        raise FileNotFoundError(
            f"motion model {chosen} not found; train and ship it (models/README.md) or set HRC_MOTION_MODEL_PATH"
        )
    log.info("loading motion model %s", chosen)
    return LearnedPredictor(load_model(chosen), name=f"dct_former:{chosen.stem}", torchscript=torchscript)
