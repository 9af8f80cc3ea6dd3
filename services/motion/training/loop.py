"""One training loop for every stage (stages are config data, training/config.py).

Checkpoints: runs/motion/<profile>/stage<N>/{last,best}.pt; ``last`` is resumed automatically
(logged) unless ``fresh``. Deterministic given the seed (CPU, use_deterministic_algorithms).
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from services.motion.model import DCTFormer, canonical_frame, covariance_features
from services.motion.training import losses
from services.motion.training.config import ProfileConfig, StageConfig, profile, with_model_options
from services.motion.training.estimated_inputs import simulate_estimated_inputs
from services.motion.windows import WindowBank, load_sequences
from shared.joints import MIRROR_PAIRS

log = logging.getLogger(__name__)
REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_RUN_DIR = REPO_ROOT / "runs" / "motion"


def stage_dir(run_dir: Path, prof: str, stage: int) -> Path:
    return run_dir / prof / f"stage{stage}"


def lr_at(step: int, progress: float, st: StageConfig) -> float:
    """Linear warm-up (steps), then cosine from lr to lr_final over schedule progress [0, 1]."""
    if step < st.warmup_steps:
        return st.lr * (step + 1) / st.warmup_steps
    p0 = st.warmup_steps / st.steps
    frac = (progress - p0) / max(1e-9, 1.0 - p0)
    frac = min(max(frac, 0.0), 1.0)
    return st.lr_final + 0.5 * (st.lr - st.lr_final) * (1 + math.cos(math.pi * frac))


def nominal_covs(shape: tuple[int, ...], sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Isotropic covariances [B,T,J,3,3] and validity 1 for ground-truth inputs."""
    b, t, j = shape[:3]
    covs = (sigma * sigma) * torch.eye(3).expand(b, t, j, 3, 3)
    return covs, torch.ones(b, t)


def _mirror(batch: np.ndarray) -> np.ndarray:
    out = batch.copy()
    out[..., 0] *= -1.0
    for a, b in MIRROR_PAIRS:
        out[:, :, [a, b]] = out[:, :, [b, a]]
    return out


def sample_batch(bank: WindowBank, prof: ProfileConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """Random stride-1 windows with the profile's augmentation, [n, K_I+K_P, J, 3]."""
    batch = bank.gather(rng.integers(0, len(bank), n))
    aug = prof.augment
    rev = rng.random(n) < aug.time_reversal_p
    batch[rev] = batch[rev, ::-1]
    if aug.mirror_p > 0:
        mir = rng.random(n) < aug.mirror_p
        batch[mir] = _mirror(batch[mir])
    lo, hi = aug.scale_range
    if hi > lo:
        batch = batch * rng.uniform(lo, hi, (n, 1, 1, 1)).astype(np.float32)
    return np.ascontiguousarray(batch)


def prepare(
    model: DCTFormer, windows: torch.Tensor, est_fraction: float, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Canonical (observed poses, cov features, targets, last GT observed) for a window batch."""
    cfg = model.cfg
    obs, target = windows[:, : cfg.k_in], windows[:, cfg.k_in :]
    b, t, j = obs.shape[:3]
    # GT inputs: isotropic nominal Σ is rotation invariant, so its features are a constant.
    nom_c, nom_v = nominal_covs((1, 1, j), cfg.nominal_input_sigma_m)
    feats = covariance_features(nom_c, nom_v).expand(b, t, -1)
    n_est = int(round(est_fraction * b))
    if n_est:
        noisy, c_est, v_est = simulate_estimated_inputs(obs[:n_est], gen)
        obs = torch.cat([noisy, obs[n_est:]], 0)
    origin, rot = canonical_frame(obs, cfg.canonicalize, cfg.hip_joints)
    rt = rot[:, None, None]
    obs_c = (obs - origin) @ rot.transpose(1, 2)[:, None]
    tgt_c = (target - origin) @ rot.transpose(1, 2)[:, None]
    last_gt = (windows[:, cfg.k_in - 1 : cfg.k_in] - origin) @ rot.transpose(1, 2)[:, None]
    if n_est:
        cov_c = rt[:n_est] @ c_est @ rt[:n_est].transpose(-1, -2)
        feats = torch.cat([covariance_features(cov_c, v_est), feats[n_est:]], 0)
    return obs_c, feats, tgt_c, last_gt


@torch.no_grad()
def evaluate(
    model: DCTFormer, windows: torch.Tensor, est_fraction: float = 0.0, batch: int = 1024
) -> dict[str, float]:
    """Validation MPJPE (mm, 10 frames) and NLL (nats, m) on GT inputs; with ``est_fraction``
    > 0 also ``nll_mixed``: NLL under the stage's input mix (fixed seed), which stage 4 selects on
    (GT-input NLL alone would always prefer the stage-3 model)."""
    model.eval()
    err, nll, nll_mixed, n = 0.0, 0.0, 0.0, 0
    gen = torch.Generator().manual_seed(0)
    for i in range(0, windows.shape[0], batch):
        w = windows[i : i + batch]
        obs, feats, tgt, _ = prepare(model, w, 0.0, gen)
        mean, chol = model(obs, feats)
        err += float(torch.linalg.vector_norm(mean - tgt, dim=-1).mean()) * w.shape[0]
        nll += float(losses.nll(tgt, mean, chol)) * w.shape[0]
        if est_fraction > 0:
            obs, feats, tgt, _ = prepare(model, w, est_fraction, gen)
            mean, chol = model(obs, feats)
            nll_mixed += float(losses.nll(tgt, mean, chol)) * w.shape[0]
        n += w.shape[0]
    model.train()
    out = {"mpjpe_mm": 1000.0 * err / n, "nll": nll / n}
    if est_fraction > 0:
        out["nll_mixed"] = nll_mixed / n
    return out


@torch.no_grad()
def init_head_from_errors(model: DCTFormer, windows: torch.Tensor) -> None:
    """Set the σ bias to the per-(frame, joint) RMS per-axis error of the current means."""
    gen = torch.Generator().manual_seed(1)
    obs, feats, tgt, _ = prepare(model, windows, 0.0, gen)
    mean, _ = model(obs, feats)
    rms = torch.sqrt(((mean - tgt) ** 2).mean(dim=(0, 3)))  # [K_P, J]
    target = (rms - model.sigma_min).clamp(min=1e-4)
    from services.motion.cholesky import inverse_softplus

    last = model.head_mlp[-1]
    bias = torch.zeros(model.k_pred, model.num_joints, 6)
    bias[..., :3] = inverse_softplus(target)[..., None]
    last.bias.copy_(bias.flatten())
    last.weight.mul_(0.1)


def _trainable(model: DCTFormer, st: StageConfig) -> list[torch.nn.Parameter]:
    if st.trains == "backbone":
        params = model.backbone_parameters()
    elif st.trains == "head":
        params = model.head_parameters()
    else:
        params = list(model.parameters())
    if st.estimated_input_fraction == 0:  # the noise shrinkage is only identifiable on noisy inputs
        params = [p for p in params if p is not model.velocity_shrink]
    keep = {id(p) for p in params}
    for p in model.parameters():
        p.requires_grad_(id(p) in keep)
    return params


def stage_loss(
    model: DCTFormer, st: StageConfig, windows: torch.Tensor, progress: float, gen: torch.Generator
) -> tuple[torch.Tensor, dict[str, float]]:
    obs, feats, tgt, last_gt = prepare(model, windows, st.estimated_input_fraction, gen)
    mean, chol = model(obs, feats)
    frac = min(progress, 1.0)
    lam = st.pose_weight_start + (st.pose_weight_end - st.pose_weight_start) * frac
    total = torch.zeros(())
    parts: dict[str, float] = {}
    if lam > 0:
        pose = losses.mpjpe(mean, tgt) if st.pose_loss == "mpjpe_m" else losses.l1_mm(mean, tgt)
        total = total + lam * pose
        parts["pose"] = float(pose.detach())
    if st.velocity_weight > 0:
        vel = losses.velocity_loss(mean, tgt, last_gt)
        total = total + st.velocity_weight * vel
    if st.nll_weight > 0:
        nll = losses.nll(tgt, mean, chol)
        total = total + st.nll_weight * nll
        parts["nll"] = float(nll.detach())
    return total, parts


def load_checkpoint_model(path: Path) -> DCTFormer:
    """Rebuild a model from a training or shipped checkpoint (config stored inside)."""
    from services.motion.learned_predictor import load_model

    return load_model(path).train()


def run_stage(
    prof_name: str,
    stage_no: int,
    run_dir: Path = DEFAULT_RUN_DIR,
    data_dir: str | None = None,
    fresh: bool = False,
    steps_override: int | None = None,
    model_options: dict[str, str] | None = None,
) -> Path:
    """Train one stage; returns the path of its best checkpoint. ``model_options`` replace model-config
    fields of a stage that builds a fresh model (a later stage takes its config from the checkpoint)."""
    prof = profile(prof_name)
    if stage_no not in prof.stages:
        raise ValueError(f"profile {prof_name} has stages {sorted(prof.stages)}, not {stage_no}")
    st = prof.stages[stage_no]
    if model_options:
        if st.init_from_stage is not None:
            raise ValueError(f"stage {stage_no} starts from stage {st.init_from_stage}'s checkpoint and takes its "
                             "model config from there; pass model options to the stage that builds the model")
        prof = with_model_options(prof, model_options)
    if steps_override:
        st = st.model_copy(update={"steps": steps_override})
    torch.set_num_threads(prof.threads)
    torch.use_deterministic_algorithms(True)
    seed = prof.seed + 1000 * stage_no
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    out = stage_dir(run_dir, prof_name, stage_no)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps({"profile": prof.model_dump(mode="json"), "stage": st.model_dump(mode="json")}, indent=1)
    )
    log.info("profile %s stage %d: %s", prof_name, stage_no, st.model_dump())

    length = prof.model.k_in + prof.model.k_pred
    train = WindowBank(load_sequences(prof.train_subjects, prof.protocol, prof.phases, data_dir), length)
    valid_bank = WindowBank(load_sequences(prof.valid_subjects, prof.protocol, prof.phases, data_dir), length)
    vidx = np.sort(np.random.default_rng(7).choice(len(valid_bank), prof.valid_windows, replace=False))
    valid = torch.from_numpy(valid_bank.gather(vidx))
    log.info("train windows %d, validation windows %d", len(train), valid.shape[0])

    if st.init_from_stage is not None:
        src = stage_dir(run_dir, prof_name, st.init_from_stage) / "best.pt"
        if not src.is_file():
            raise FileNotFoundError(
                f"stage {stage_no} starts from {src}; run "
                f"`python -m services.motion.training --profile {prof_name} --stage {st.init_from_stage}` first"
            )
        model = load_checkpoint_model(src)
    else:
        model = DCTFormer(prof.model)
    params = _trainable(model, st)
    opt = torch.optim.AdamW(params, lr=st.lr, weight_decay=st.weight_decay)
    step, best = 0, {"score": float("inf")}
    ref_mpjpe = None
    minutes_before = 0.0
    last_path = out / "last.pt"
    if last_path.is_file() and not fresh:
        ck = torch.load(last_path, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        step, best, ref_mpjpe = ck["step"], ck["best"], ck.get("ref_mpjpe")
        minutes_before = ck.get("minutes", 0.0)
        rng.bit_generator.state = ck["np_rng"]
        gen.set_state(ck["torch_gen"])
        torch.set_rng_state(ck["torch_rng"])
        log.info("resumed %s at step %d", last_path, step)
    elif st.init_head_from_errors:
        init_head_from_errors(model, torch.from_numpy(sample_batch(train, prof, 4096, rng)))
    start_metrics = None
    nll_key = "nll_mixed" if st.estimated_input_fraction > 0 else "nll"
    if ref_mpjpe is None:
        start_metrics = evaluate(model, valid, st.estimated_input_fraction)
        ref_mpjpe = start_metrics["mpjpe_mm"]
        log.info("start validation %s", start_metrics)

    def save(path: Path) -> None:
        torch.save(
            {"model": model.state_dict(), "optim": opt.state_dict(), "step": step, "best": best,
             "ref_mpjpe": ref_mpjpe, "np_rng": rng.bit_generator.state, "torch_gen": gen.get_state(),
             "torch_rng": torch.get_rng_state(), "model_config": model.cfg.model_dump(mode="json"),
             "profile": prof_name, "stage": stage_no, "minutes": minutes()},
            path,
        )

    t0 = time.monotonic()

    def minutes() -> float:
        return minutes_before + (time.monotonic() - t0) / 60.0

    if start_metrics is not None and st.select_by == "nll":
        # The starting point is a valid fallback: best.pt exists even if no step meets the
        # MPJPE constraint (then the stage leaves the model as it received it).
        best = {"score": start_metrics[nll_key], "step": 0, **start_metrics}
        save(out / "best.pt")

    def progress() -> float:
        return max(step / st.steps, minutes() / st.time_budget_minutes)

    model.train()
    bar = tqdm(total=st.steps, initial=step, desc=f"{prof_name} stage {stage_no}", mininterval=5.0)
    try:
        while progress() < 1.0:
            prog = progress()
            for g in opt.param_groups:
                g["lr"] = lr_at(step, prog, st)
            windows = torch.from_numpy(sample_batch(train, prof, st.batch_size, rng))
            loss, parts = stage_loss(model, st, windows, prog, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, st.clip_norm)
            opt.step()
            step += 1
            bar.update(1)
            bar.set_postfix(refresh=False, loss=f"{float(loss.detach()):.4f}",
                            **{k: f"{v:.4f}" for k, v in parts.items()})
            done = progress() >= 1.0
            if step % st.eval_every == 0 or done:
                metrics = evaluate(model, valid, st.estimated_input_fraction)
                ok = metrics["mpjpe_mm"] <= ref_mpjpe * (1 + st.max_mpjpe_increase)
                score = metrics["mpjpe_mm"] if st.select_by == "mpjpe" else metrics[nll_key]
                if score < best["score"] and (st.select_by == "mpjpe" or ok):
                    best = {"score": score, "step": step, **metrics}
                    save(out / "best.pt")
                save(last_path)
                log.info("step %d progress %.3f lr %.2e val %s best %s", step, progress(),
                         lr_at(step, progress(), st), metrics, best)
        if step < st.steps:
            log.warning("stage %d: time budget %.0f min bound at step %d of %d (machine load)",
                        stage_no, st.time_budget_minutes, step, st.steps)
    finally:
        bar.close()
    (out / "result.json").write_text(json.dumps({"best": best, "steps": step,
                                                 "minutes": minutes()}, indent=1))
    log.info("stage %d done in %.1f min, best %s", stage_no, minutes(), best)
    return out / "best.pt"
