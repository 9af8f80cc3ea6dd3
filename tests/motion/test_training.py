"""Training: stage-2 freezing, overfitting a tiny batch, determinism, stage configs, model options."""
from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from services.motion.model import DCTFormer
from services.motion.model_config import MotionModelConfig
from services.motion.training import losses
from services.motion.training.config import StageConfig, profile, with_model_options
from services.motion.training.loop import _trainable, init_head_from_errors, run_stage, stage_loss


def _windows(b: int = 32, seed: int = 0) -> torch.Tensor:
    """Synthetic smooth motion: per-joint sinusoids + drift, metres, [b, 60, 13, 3]."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(60.0)[None, :, None, None] * 0.04
    amp = 0.2 * torch.rand(b, 1, 13, 3, generator=g)
    freq = 0.5 + 1.5 * torch.rand(b, 1, 13, 3, generator=g)
    phase = 6.28 * torch.rand(b, 1, 13, 3, generator=g)
    base = torch.randn(b, 1, 13, 3, generator=g) * 0.3
    return base + amp * torch.sin(6.28 * freq * t + phase)


def _run(model: DCTFormer, st: StageConfig, steps: int, windows: torch.Tensor) -> list[float]:
    params = _trainable(model, st)
    opt = torch.optim.Adam(params, lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    out = []
    for i in range(steps):
        loss, _ = stage_loss(model, st, windows, i / steps, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        out.append(float(loss.detach()))
    return out


def test_stage2_freezes_backbone_bit_identical() -> None:
    torch.manual_seed(0)
    model = DCTFormer(MotionModelConfig())
    w = _windows()
    init_head_from_errors(model, w)
    backbone = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("head_")}
    head = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("head_")}
    _run(model, profile("deployment").stages[2], 5, w)
    after = model.state_dict()
    for k, v in backbone.items():
        assert torch.equal(after[k], v), f"backbone tensor {k} changed in stage 2"
    assert any(not torch.equal(after[k], v) for k, v in head.items())


def test_overfit_tiny_batch() -> None:
    torch.manual_seed(0)
    model = DCTFormer(MotionModelConfig())
    w = _windows()
    # GT inputs only: the deployment stage 1 also draws estimated inputs, which a tiny batch cannot memorise.
    st = profile("deployment").stages[1].model_copy(update={"estimated_input_fraction": 0.0})
    zero_vel = float(losses.mpjpe(w[:, 49:50].expand(-1, 10, -1, -1), w[:, 50:]))
    _run(model, st, 200, w)
    model.eval()
    from services.motion.training.loop import prepare

    with torch.no_grad():
        obs, feats, tgt, _ = prepare(model, w, 0.0, torch.Generator())
        mean, _ = model(obs, feats)
    err = float(losses.mpjpe(mean, tgt))
    assert err < 0.2 * zero_vel, (err, zero_vel)


def test_same_seed_same_losses() -> None:
    w = _windows(8)
    st = profile("deployment").stages[1]
    assert st.estimated_input_fraction > 0  # the simulated estimated inputs are seeded too
    runs = []
    for _ in range(2):
        torch.manual_seed(3)
        runs.append(_run(DCTFormer(MotionModelConfig()), st, 5, w))
    assert runs[0] == runs[1]


def test_stage_configs_are_consistent() -> None:
    for name, final in (("deployment", 4), ("literature", 3)):
        prof = profile(name)
        assert prof.final_stage == final
        assert prof.stages[1].trains == "backbone" and prof.stages[1].nll_weight == 0
        assert prof.stages[2].trains == "head"
        assert prof.stages[3].pose_weight_start > prof.stages[3].pose_weight_end  # λ reduced
    with pytest.raises(ValueError):
        StageConfig(number=9, description="bad", trains="head", steps=1, nll_weight=0.0)
    with pytest.raises(ValueError):
        profile("nope")


def test_noise_shrinkage_trains_only_on_estimated_inputs() -> None:
    """GT-only stages leave velocity_shrink out (it is not identifiable there, and they stay the
    model without it); a stage with estimated inputs trains it."""
    model = DCTFormer(MotionModelConfig(velocity_residual=True))
    gt_only = profile("literature").stages[3]
    mixed = profile("deployment").stages[3]
    assert gt_only.estimated_input_fraction == 0 and mixed.estimated_input_fraction > 0
    assert all(p is not model.velocity_shrink for p in _trainable(model, gt_only))
    assert not model.velocity_shrink.requires_grad
    assert any(p is model.velocity_shrink for p in _trainable(model, mixed))
    assert model.velocity_shrink.requires_grad


def test_model_options_replace_validated_fields_and_refuse_unknown_ones() -> None:
    base = profile("deployment")
    changed = with_model_options(base, {"embed_norm": "false", "dct_k": "20"})
    assert changed.model.embed_norm is False and changed.model.dct_k == 20
    assert base.model.embed_norm is True and changed.stages == base.stages
    with pytest.raises(ValueError, match="unknown model option"):
        with_model_options(base, {"embed_nrom": "false"})
    with pytest.raises(ValidationError, match="dct_k"):
        with_model_options(base, {"dct_k": "60"})


def test_model_options_are_refused_for_a_stage_that_loads_its_model() -> None:
    with pytest.raises(ValueError, match="takes its model config"):
        run_stage("deployment", 3, model_options={"embed_norm": "false"})


def test_sentinel_profile_is_the_deployment_stage1_on_gt_inputs_without_embed_norm() -> None:
    """The SLU sentinel: deployment protocol and stage 1, only the two documented differences."""
    dep, sen = profile("deployment"), profile("sentinel")
    assert sen.protocol == "deployment" == dep.protocol and sen.final_stage == 1 and sorted(sen.stages) == [1]
    assert sen.model.embed_norm is False and dep.model.embed_norm is True
    assert sen.model.model_copy(update={"embed_norm": True}) == dep.model
    assert sen.stages[1].estimated_input_fraction == 0.0 < dep.stages[1].estimated_input_fraction
    same = {"description", "estimated_input_fraction"}
    assert sen.stages[1].model_dump(exclude=same) == dep.stages[1].model_dump(exclude=same)
    assert (sen.train_subjects, sen.valid_subjects, sen.augment, sen.seed) == (
        dep.train_subjects, dep.valid_subjects, dep.augment, dep.seed)


def test_ship_one_stage_profile_writes_one_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from services.motion.learned_predictor import load_model
    from services.motion.training.loop import stage_dir
    from services.motion.training.ship import ship

    prof = profile("sentinel")
    model = DCTFormer(prof.model)
    src = stage_dir(tmp_path / "runs", "sentinel", 1)
    src.mkdir(parents=True)
    torch.save({"model": model.state_dict(), "model_config": prof.model.model_dump()}, src / "best.pt")
    (src / "config.json").write_text(json.dumps({"stage": 1}))
    (src / "result.json").write_text(json.dumps({"best": {"mpjpe_mm": 1.0}}))
    written = ship("sentinel", tmp_path / "runs", tmp_path / "models")
    assert [p.name for p in written] == ["motion_sentinel_j13.pt"]
    back = load_model(written[0])
    assert back.cfg.embed_norm is False
    assert all(torch.equal(a, b) for a, b in zip(back.state_dict().values(), model.state_dict().values(), strict=True))
