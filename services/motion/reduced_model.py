"""The paper's reduced motion model for SLU_mot: head + both wrists at step K_I + K_P/2 (t = 9).

Why reduced: SLU's query cost is linear in the output dimension (paper Sec. III-D). Why a readout
tail: the full backbone Jacobian costs ~60 ms per window on this CPU, the readout one ~0.5 ms, and
SLU_mot runs on every 40 ms tick. SLU therefore linearises the readout parameters — the final
LayerNorm affine, the low/high-frequency MLPs and the output projection (35,815 of the 117 k backbone
parameters) — at the frozen trunk's normalised tokens, like the allowed "pose head only" variant of
SLU_2D. The covariance head is not involved (the means do not depend on it). The Jacobian is
analytic (a few matmuls; tests check it against ``torch.func``); :func:`full_backbone_reduction`
gives the whole-backbone variant for offline comparison.

World-frame outputs: mean_w = R^T mean_c + origin, so the Jacobian carries the per-window yaw R.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from services.motion.model import DCTFormer, WorldPredictor, canonical_frame, covariance_features, velocity_noise_shrink
from shared.joints import JOINT_INDEX
from shared.slu import Batch, Factor, ModuleReduction

REDUCED_JOINTS: tuple[int, ...] = (JOINT_INDEX["head"], JOINT_INDEX["l_wrist"], JOINT_INDEX["r_wrist"])
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)


def reduced_step(k_pred: int) -> int:
    """Index into the K_P predicted frames of step K_I + K_P/2 (frame K_I + 1 is index 0)."""
    return max(k_pred // 2 - 1, 0)


class MotionTrunk(nn.Module):
    """World (poses, covs, valid) -> LayerNorm-normalised trunk tokens, yaw R, last selected joints.

    ``DCTFormer.trunk`` plus the final LayerNorm without its affine part (parity with the full model
    is tested)."""

    def __init__(self, core: DCTFormer, joints: tuple[int, ...], step: int = 0) -> None:
        super().__init__()
        self.core = core
        # The optional velocity-residual term is parameter-free here (its gain is not linearised);
        # without it the gain is a zero buffer, so the offset is the last pose.
        self.vel_scale = core.velocity_gain_scale * float(core.velocity_gain.detach()[step]) * (step + 1)
        self.step = step
        self.canonicalize = core.cfg.canonicalize
        self.hips = core.cfg.hip_joints
        self.eps = core.norm.eps
        self.joints = list(joints)

    def forward(self, poses: torch.Tensor, covs: torch.Tensor, valid: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.core
        origin, rot = canonical_frame(poses, self.canonicalize, self.hips)
        pc = torch.einsum("bij,btkj->btki", rot, poses - origin)
        cc = torch.einsum("bij,btkjl,bml->btkim", rot, covs, rot)
        feats = covariance_features(cc, valid)
        tokens = c.trunk(pc, feats)
        xhat = F.layer_norm(tokens, (tokens.shape[-1],), eps=self.eps)
        last, prev = poses[:, -1, self.joints], poses[:, -2, self.joints]
        shrink = velocity_noise_shrink(feats, c.velocity_shrink.detach(), c.num_joints,
                                       c.nominal_input_sigma)[:, self.step, self.joints]
        return xhat, rot, (last + self.vel_scale * shrink * (last - prev)).flatten(1)


def _gelu_grad(x: torch.Tensor) -> torch.Tensor:
    """d/dx of the exact (erf) GELU used by nn.GELU()."""
    return 0.5 * (1.0 + torch.erf(x * _INV_SQRT2)) + x * torch.exp(-0.5 * x * x) * _INV_SQRT2PI


class MotionReducedModel:
    """:class:`shared.slu.ReducedModel` of the DCT transformer (readout parameters).

    Inputs of ``prepare``: world poses [B, K_I, J, 3] m, covs [B, K_I, J, 3, 3] m^2, valid [B, K_I].
    Batch: (xhat [B, D, d], R [B, 3, 3], offset [B, 9]). Output: world means [B, 9] (3 joints x xyz).
    """

    PARAM_NAMES: tuple[str, ...] = (
        "norm.weight", "norm.bias",
        "mlp_low.0.weight", "mlp_low.0.bias", "mlp_low.2.weight", "mlp_low.2.bias",
        "mlp_high.0.weight", "mlp_high.0.bias", "mlp_high.2.weight", "mlp_high.2.bias",
        "out.weight", "out.bias",
    )

    def __init__(self, core: DCTFormer, joints: tuple[int, ...] = REDUCED_JOINTS, step: int | None = None,
                 script: bool = True) -> None:
        core = core.eval()
        self.core = core
        self.joints = tuple(joints)
        self.step = reduced_step(core.k_pred) if step is None else step
        if not 0 <= self.step < core.k_pred:
            raise ValueError(f"step {self.step} outside the {core.k_pred} predicted frames")
        self.out_dim = 3 * len(self.joints)
        self.name = f"dct_former_readout_j{'-'.join(map(str, self.joints))}_step{self.step}"
        named = dict(core.named_parameters())
        self.params = {n: named[n].detach() for n in self.PARAM_NAMES}
        self.low = core.low
        self.coef = core.dct_in[:, core.readout_offset + self.step].detach().clone()  # c_n: IDCT readout weights
        trunk = MotionTrunk(core, self.joints, self.step).eval()
        self.trunk: nn.Module = trunk
        if script:
            try:
                self.trunk = torch.jit.freeze(torch.jit.script(trunk))
            except Exception as exc:  # noqa: BLE001  (eager is correct, only slower)
                import logging

                logging.getLogger(__name__).warning("trunk not scriptable (%s); running eager", exc)
        cols = torch.tensor([3 * j + a for j in self.joints for a in range(3)])
        self._cols = cols

    # ------------------------------------------------------------------ ReducedModel
    def prepare(self, poses: torch.Tensor, covs: torch.Tensor, valid: torch.Tensor) -> Batch:
        with torch.inference_mode():
            xhat, rot, offset = self.trunk(poses, covs, valid)
        return xhat.clone(), rot.clone(), offset.clone()

    def _branches(self, params: dict[str, torch.Tensor], h: torch.Tensor) -> torch.Tensor:
        lo, hi = h[:, : self.low], h[:, self.low:]
        lo = lo + F.linear(F.gelu(F.linear(lo, params["mlp_low.0.weight"], params["mlp_low.0.bias"])),
                           params["mlp_low.2.weight"], params["mlp_low.2.bias"])
        hi = hi + F.linear(F.gelu(F.linear(hi, params["mlp_high.0.weight"], params["mlp_high.0.bias"])),
                           params["mlp_high.2.weight"], params["mlp_high.2.bias"])
        return torch.cat([lo, hi], 1)

    def forward(self, params: dict[str, torch.Tensor], xhat: torch.Tensor, rot: torch.Tensor,
                offset: torch.Tensor) -> torch.Tensor:
        h = xhat * params["norm.weight"] + params["norm.bias"]
        h2 = self._branches(params, h)
        y = F.linear(h2, params["out.weight"], params["out.bias"])  # [B, D, 3J] canonical DCT coeffs
        m = torch.einsum("n,bnc->bc", self.coef.to(y.dtype), y)[:, self._cols]
        m = m.reshape(m.shape[0], len(self.joints), 3)
        world = torch.einsum("bji,bkj->bki", rot, m)  # R^T m per joint
        return world.reshape(world.shape[0], -1) + offset

    def readout_features(self, xhat: torch.Tensor) -> torch.Tensor:
        """z = sum_n c_n h2_n [B, d]: the feature the output projection reads (Mahalanobis baseline)."""
        with torch.no_grad():
            p = self.params
            h2 = self._branches(p, xhat * p["norm.weight"] + p["norm.bias"])
            return torch.einsum("n,bnd->bd", self.coef.to(h2.dtype), h2)

    # ------------------------------------------------------------------ analytic Jacobian
    def factors(self, xhat: torch.Tensor, rot: torch.Tensor, offset: torch.Tensor) -> dict[str, Factor]:
        """J per parameter block in factored form (backprop of the readout written out as matmuls).

        Linear weights are outer products (out, second MLP layer: every output shares the input) or
        row-scaled matrices (first MLP layer); ``slu.jacobian`` densifies them to [B, t, p]."""
        p = self.params
        b = xhat.shape[0]
        t = self.out_dim
        c = self.coef.to(xhat.dtype)
        gamma, beta = p["norm.weight"], p["norm.bias"]
        wo = p["out.weight"]
        h = xhat * gamma + beta
        # g_o: d out_o / d m_c (39): rotation column of the selected joint/axis.
        g = xhat.new_zeros(b, len(self.joints), 3, wo.shape[0])
        for js, j in enumerate(self.joints):
            g[:, js, :, 3 * j:3 * j + 3] = rot.transpose(1, 2)  # g[b, js, a, 3j + b2] = R[b2, a]
        g = g.reshape(b, t, -1)
        w = g @ wo  # [B, t, d]: Wo^T g_o
        parts: dict[str, Factor] = {}
        # d out / d h_n = c_n (w + W1^T (gelu'(pre_n) * q)) per token n; the LayerNorm affine only needs its
        # sums over tokens (plain and weighted by xhat_n), so they are accumulated without forming it
        d_gamma = xhat.new_zeros(b, t, xhat.shape[2])
        d_beta = xhat.new_zeros(b, t, xhat.shape[2])
        h2_chunks = []
        for name, sl in (("mlp_low", slice(0, self.low)), ("mlp_high", slice(self.low, None))):
            hr, cr = h[:, sl], c[sl]
            w1, b1 = p[f"{name}.0.weight"], p[f"{name}.0.bias"]
            w2, b2 = p[f"{name}.2.weight"], p[f"{name}.2.bias"]
            pre = F.linear(hr, w1, b1)
            act = F.gelu(pre)
            gp = _gelu_grad(pre)
            h2_chunks.append(hr + F.linear(act, w2, b2))
            abar = cr @ act  # sum_n c_n act_n [B, hidden]
            q = w @ w2  # [B, t, hidden]: W2^T w_o
            cgp = gp * cr[:, None]  # c_n gelu'(pre_n)
            m_mat = cgp.transpose(1, 2) @ hr  # [B, hidden, d]
            parts[f"{name}.0.weight"] = Factor("rowscale", q, m_mat)
            parts[f"{name}.0.bias"] = Factor("dense", q * cgp.sum(1).unsqueeze(1))
            parts[f"{name}.2.weight"] = Factor("outer", w, abar)
            parts[f"{name}.2.bias"] = Factor("dense", w * cr.sum())
            xr = xhat[:, sl]
            d_beta = d_beta + w * cr.sum() + parts[f"{name}.0.bias"].a @ w1
            d_gamma = d_gamma + w * (cr @ xr).unsqueeze(1) + q @ (w1 * (cgp.transpose(1, 2) @ xr))
        z = c @ torch.cat(h2_chunks, 1)  # [B, d]
        parts["out.weight"] = Factor("outer", g, z)
        parts["out.bias"] = Factor("dense", g * c.sum())
        parts["norm.weight"] = Factor("dense", d_gamma)
        parts["norm.bias"] = Factor("dense", d_beta)
        return parts


def full_backbone_reduction(core: DCTFormer, joints: tuple[int, ...] = REDUCED_JOINTS,
                            step: int | None = None) -> ModuleReduction:
    """Same reduced outputs, linearised over every backbone parameter (offline comparison only)."""
    st = reduced_step(core.k_pred) if step is None else step
    wp = WorldPredictor(core.eval()).eval()
    head = {id(q) for q in core.head_parameters()}
    names = [n for n, q in wp.named_parameters() if id(q) not in head]
    sel = list(joints)

    def select(out: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        return out[0][:, st, sel].flatten(1)

    return ModuleReduction(wp, select, 3 * len(sel), names, name=f"dct_former_backbone_step{st}")
