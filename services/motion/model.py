"""DCT transformer with input-uncertainty path and bounded Cholesky covariance head.

The paper's §III-B: DCT over time of poses and covariances, embedding + learnable positional
encodings, covariance embedding × learnable factor added before the transformer blocks,
separate MLPs for low/high-frequency coefficients after attention, recombination, inverse DCT,
residual to the last observed frame (zero-initialised output: untrained == zero velocity),
Cholesky head (Russell & Reale 2021) on detached features.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from services.motion.cholesky import bounded_cholesky
from services.motion.model_config import MotionModelConfig
from services.motion.dct import dct, dct_matrix, idct



# The ramp gain is one scalar among ~10^5 weights; Adam moves each by ~lr per step, so the gain
# is stored / 10 to reach O(1) within the first thousand steps (1,200-step A/B: 0.2 unscaled).
VELOCITY_GAIN_SCALE = 10.0


def covariance_features(covs: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[B,T,J,3,3] m² + validity [B,T] -> [B,T,6J+1]: scaled log σ per axis, 3 correlations.

    Log scale because triangulated Σ spans many decades (failed triangulations 1e17 mm²).
    """
    var = torch.diagonal(covs, dim1=-2, dim2=-1).clamp(min=1e-12)
    sig = torch.sqrt(var)
    # log σ clamped to [log 1 mm, log 1 m] = [-6.9078, 0] and mapped to [-1, 1].
    logsig = torch.log(sig).clamp(-6.907755278982137, 0.0)
    logsig = 2.0 * logsig / 6.907755278982137 + 1.0
    r01 = covs[..., 0, 1] / (sig[..., 0] * sig[..., 1])
    r02 = covs[..., 0, 2] / (sig[..., 0] * sig[..., 2])
    r12 = covs[..., 1, 2] / (sig[..., 1] * sig[..., 2])
    corr = torch.stack([r01, r02, r12], -1).clamp(-1.0, 1.0)
    feats = torch.cat([logsig, corr], -1).flatten(2)
    return torch.cat([feats, valid.unsqueeze(-1).to(feats.dtype)], -1)


def velocity_noise_shrink(cov_feats: torch.Tensor, theta: torch.Tensor, num_joints: int,
                          nominal_sigma_m: float) -> torch.Tensor:
    """cov_feats [B,T,6J+1], theta [K] -> Wiener factor 1 / (1 + nu_k (s_j - S_REF)_+ / S_REF)
    [B,K,J,1] in (0, 1] for the ramp term; s_j = per-axis variance of p_-1 - p_-2 from the input
    covariances, S_REF = that of two frames at the nominal (GT-input) sigma, nu_k = 10 max(theta_k, 0).

    Why: the ramp extrapolates p_-1 - p_-2, the noisiest velocity estimate; with estimated
    (triangulated) inputs its noise grows with the step. Shrinking it by the input variance the
    covariances state lets one model keep the full ramp on clean inputs and damp it on noisy ones
    (theta = 0: factor exactly 1, the model without shrinkage)."""
    shrink_ref_m2 = 2.0 * nominal_sigma_m * nominal_sigma_m
    log_sigma_span = 6.907755278982137  # as in covariance_features (TorchScript reads no module globals)
    b = cov_feats.shape[0]
    logsig = cov_feats[:, -2:, : 6 * num_joints].reshape(b, 2, num_joints, 6)[..., :3]
    var = torch.exp((logsig - 1.0) * log_sigma_span)  # σ² per axis (m²), from the features' log σ
    # Per-axis variance of the finite difference beyond that of the nominal input (GT inputs carry
    # the nominal 7 mm: no shrinkage there, whatever theta).
    s = (var.sum(1).mean(-1) - shrink_ref_m2).clamp(min=0.0)  # [B, J]
    nu = 10.0 * theta.clamp(min=0.0)  # scaled like VELOCITY_GAIN_SCALE: O(1) within ~1,000 Adam steps
    return (1.0 / (1.0 + nu.view(1, -1, 1) * (s / shrink_ref_m2).unsqueeze(1))).unsqueeze(-1)


def _zero_velocity_shrink_if_absent(module: nn.Module, state_dict: dict, prefix: str, *_: object) -> None:
    state_dict.setdefault(prefix + "velocity_shrink", torch.zeros_like(module.velocity_shrink))


def yaw_frame(poses: torch.Tensor, hips: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Origin [B,1,1,3] (last hip centre) and rotation R [B,3,3] putting the last hip vector on +x.

    Canonical coordinates are p_c = R (p - origin); only yaw (about z, gravity) is removed.
    """
    last = poses[:, -1]
    origin = (0.5 * (last[:, hips[0]] + last[:, hips[1]])).unsqueeze(1).unsqueeze(1)
    hv = last[:, hips[0]] - last[:, hips[1]]
    norm = torch.sqrt(hv[:, 0] * hv[:, 0] + hv[:, 1] * hv[:, 1])
    # Degenerate hips (coincident, or hip vector vertical): keep the world yaw (identity).
    ok = norm > 1e-6
    safe = torch.where(ok, norm, torch.ones_like(norm))
    c = torch.where(ok, hv[:, 0] / safe, torch.ones_like(norm))
    s = torch.where(ok, hv[:, 1] / safe, torch.zeros_like(norm))
    zero = torch.zeros_like(c)
    one = torch.ones_like(c)
    rot = torch.stack(
        [torch.stack([c, s, zero], -1), torch.stack([-s, c, zero], -1),
         torch.stack([zero, zero, one], -1)],
        -2,
    )
    return origin, rot


def canonical_frame(
    poses: torch.Tensor, canonicalize: bool, hips: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """``yaw_frame`` when canonicalising (deployment), else zero origin and identity."""
    if canonicalize:
        return yaw_frame(poses, hips)
    b = poses.shape[0]
    origin = torch.zeros(b, 1, 1, 3, dtype=poses.dtype, device=poses.device)
    rot = torch.eye(3, dtype=poses.dtype, device=poses.device).expand(b, 3, 3)
    return origin, rot


class EncoderBlock(nn.Module):
    """Pre-LN transformer block: multi-head self-attention over DCT tokens + GELU FFN."""

    def __init__(self, d: int, heads: int, ff: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)
        self.ff1 = nn.Linear(d, ff)
        self.ff2 = nn.Linear(ff, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, d // self.heads).permute(
            2, 0, 3, 1, 4
        ).unbind(0)
        att = F.scaled_dot_product_attention(q, k, v)
        x = x + self.proj(att.transpose(1, 2).reshape(b, n, d))
        return x + self.ff2(F.gelu(self.ff1(self.norm2(x))))


def _mlp(d: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, d))


class DCTFormer(nn.Module):
    """Predicts μ [B,K_P,J,3] and lower-triangular L [B,K_P,J,3,3] in the canonical frame."""

    def __init__(self, cfg: MotionModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        j3 = cfg.num_joints * 3
        d = cfg.d_model
        self.num_joints = cfg.num_joints
        self.k_pred = cfg.k_pred
        self.low = cfg.low_tokens
        self.readout_offset = cfg.readout_offset
        self.sigma_min = cfg.sigma_min_m
        self.offdiag_bound = cfg.offdiag_bound
        self.register_buffer(
            "dct_in", torch.tensor(dct_matrix(cfg.k_in)[: cfg.dct_k], dtype=torch.float32)
        )
        # Backbone.
        # LayerNorm per token discards each frequency band's magnitude; without it the (pre-LN)
        # residual stream carries the motion amplitude (siMLPe keeps an unnormalised path too).
        self.embed = (nn.Sequential(nn.Linear(j3, d), nn.LayerNorm(d), nn.GELU()) if cfg.embed_norm
                      else nn.Sequential(nn.Linear(j3, d)))
        self.pos = nn.Parameter(torch.zeros(cfg.dct_k, d))
        nn.init.normal_(self.pos, std=0.02)
        self.use_velocity = cfg.velocity_feature
        self.vel_embed = nn.Linear(2 * j3, d)
        self.cov_embed = nn.Sequential(nn.Linear(cfg.num_joints * 6 + 1, d), nn.LayerNorm(d), nn.GELU())
        self.cov_scale = nn.Parameter(torch.zeros(1))  # α, 0 at start: GT training unaffected
        self.blocks = nn.ModuleList(
            [EncoderBlock(d, cfg.heads, cfg.ff_dim) for _ in range(cfg.blocks)]
        )
        # Band-limited DCT-II outputs are even about the first predicted frame, so they bend a
        # constant-velocity ramp there (the 40 ms error floor); the ramp term carries it instead.
        # Zero-initialised: an untrained model still equals zero velocity.
        # Off: a non-persistent zero, so checkpoints without the term keep their state_dict keys.
        self.use_velocity_residual = cfg.velocity_residual
        self.velocity_gain_scale = VELOCITY_GAIN_SCALE
        self.nominal_input_sigma = cfg.nominal_input_sigma_m
        if cfg.velocity_residual:
            self.velocity_gain = nn.Parameter(torch.zeros(cfg.k_pred))  # one gain per predicted step
            # Trained only in stages with estimated inputs (training/loop.py); state dicts from before
            # it load with theta = 0, exactly the model they were trained as.
            self.velocity_shrink = nn.Parameter(torch.zeros(cfg.k_pred))
            self.register_load_state_dict_pre_hook(_zero_velocity_shrink_if_absent)
        else:
            self.register_buffer("velocity_gain", torch.zeros(cfg.k_pred), persistent=False)
            self.register_buffer("velocity_shrink", torch.zeros(cfg.k_pred), persistent=False)
        self.register_buffer("ramp", torch.arange(1, cfg.k_pred + 1, dtype=torch.float32).view(1, -1, 1, 1),
                             persistent=False)
        self.norm = nn.LayerNorm(d)
        self.mlp_low = _mlp(d, cfg.mlp_hidden)
        self.mlp_high = _mlp(d, cfg.mlp_hidden)
        self.out = nn.Linear(d, j3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        # Covariance head (input detached from the backbone).
        self.head_token = nn.Linear(d, cfg.head_token_dim)
        extra = cfg.k_pred * cfg.num_joints + cfg.num_joints
        self.head_mlp = nn.Sequential(
            nn.Linear(cfg.dct_k * cfg.head_token_dim + extra, cfg.head_hidden),
            nn.GELU(),
            nn.Linear(cfg.head_hidden, cfg.k_pred * cfg.num_joints * 6),
        )

    def backbone_parameters(self) -> list[nn.Parameter]:
        """Everything except the covariance head (what stage 1 trains and stage 2 freezes)."""
        head = {id(p) for p in self.head_parameters()}
        return [p for p in self.parameters() if id(p) not in head]

    def head_parameters(self) -> list[nn.Parameter]:
        return list(self.head_token.parameters()) + list(self.head_mlp.parameters())

    def trunk(self, poses: torch.Tensor, cov_feats: torch.Tensor) -> torch.Tensor:
        """Transformer tokens before the final LayerNorm [B, dct_k, d] (also what SLU linearises at)."""
        last = poses[:, -1:]
        resid = (poses - last).flatten(2)
        tokens = self.embed(dct(resid, self.dct_in)) + self.pos
        if self.use_velocity:
            vel = torch.cat([resid[:, -1] - resid[:, -2], resid[:, -1] - resid[:, -3]], -1)
            tokens = tokens + self.vel_embed(vel).unsqueeze(1)
        tokens = tokens + self.cov_scale * self.cov_embed(dct(cov_feats, self.dct_in))
        for blk in self.blocks:
            tokens = blk(tokens)
        return tokens

    def forward(self, poses: torch.Tensor, cov_feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """poses [B,K_I,J,3] m (canonical), cov_feats [B,K_I,6J+1] -> (μ, L) canonical."""
        b = poses.shape[0]
        last = poses[:, -1:]
        h = self.norm(self.trunk(poses, cov_feats))
        h = torch.cat([h[:, : self.low] + self.mlp_low(h[:, : self.low]),
                       h[:, self.low :] + self.mlp_high(h[:, self.low :])], 1)
        frames = idct(self.out(h), self.dct_in)[:, self.readout_offset : self.readout_offset + self.k_pred]
        mean = frames.reshape(b, self.k_pred, self.num_joints, 3) + last
        if self.use_velocity_residual:
            gain = self.velocity_gain_scale * self.velocity_gain.view(1, -1, 1, 1)
            shrink = velocity_noise_shrink(cov_feats, self.velocity_shrink, self.num_joints,
                                           self.nominal_input_sigma)
            mean = mean + gain * shrink * self.ramp * (poses[:, -1:] - poses[:, -2:-1])
        # Head: detached features + detached displacement/speed cues (decoupled learning).
        hd = h.detach()
        disp = torch.linalg.vector_norm((mean - last).detach(), dim=-1).flatten(1)
        speed = torch.linalg.vector_norm(poses[:, -1] - poses[:, -2], dim=-1)
        head_in = torch.cat([self.head_token(hd).flatten(1), 10.0 * disp, 25.0 * speed], -1)
        raw = self.head_mlp(head_in).reshape(b, self.k_pred, self.num_joints, 6)
        chol = bounded_cholesky(raw, self.sigma_min, self.offdiag_bound)
        return mean, chol


class WorldPredictor(nn.Module):
    """Export wrapper: world poses + covariances in, world μ and Σ out (canonicalisation inside).

    Σ_c = R Σ Rᵀ on the way in, Σ = Rᵀ L Lᵀ R on the way out (float64); translation leaves Σ
    unchanged. Returns (μ [B,K_P,J,3] float32, Σ [B,K_P,J,3,3] float64).
    """

    def __init__(self, core: DCTFormer) -> None:
        super().__init__()
        self.core = core
        self.canonicalize = core.cfg.canonicalize
        self.hips = core.cfg.hip_joints

    def forward(
        self, poses: torch.Tensor, covs: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        origin, rot = canonical_frame(poses, self.canonicalize, self.hips)
        pc = torch.einsum("bij,btkj->btki", rot, poses - origin)
        cc = torch.einsum("bij,btkjl,bml->btkim", rot, covs, rot)
        mean_c, chol = self.core(pc, covariance_features(cc, valid))
        mean = torch.einsum("bji,btkj->btki", rot, mean_c) + origin
        # Σ = A Aᵀ with A = Rᵀ L, formed in float64: in float32 the product loses positive
        # definiteness for σ spanning 1 mm..1 m with |ρ| near the bound.
        factor = torch.einsum("bji,btkjl->btkil", rot, chol).double()
        return mean, factor @ factor.transpose(-1, -2)
