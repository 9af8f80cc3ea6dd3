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
    embed_norm: bool = Field(
        True, description="LayerNorm+GELU after the pose embedding (False keeps motion magnitude)"
    )
    velocity_residual: bool = Field(
        False, description="add g*(k+1)*(last - previous frame) to the residual, g learnable from 0"
    )
    readout_offset: int = Field(
        0, ge=0, description="first predicted frame's index on the IDCT grid (0: the grid's edge)"
    )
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
        if self.k_pred + self.readout_offset > self.k_in:
            raise ValueError(f"k_pred + readout_offset = {self.k_pred + self.readout_offset} must be "
                             f"<= k_in={self.k_in} (IDCT readout)")
        if self.low_tokens >= self.dct_k:
            raise ValueError(f"low_tokens={self.low_tokens} must be < dct_k={self.dct_k}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model={self.d_model} not divisible by heads={self.heads}")
        if self.canonicalize and max(self.hip_joints) >= self.num_joints:
            raise ValueError(f"hip_joints={self.hip_joints} out of range for J={self.num_joints}")
        return self
