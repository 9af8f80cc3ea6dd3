"""SLU against independent oracles: explicit Jacobians, dense eigendecompositions, torch.func."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from services.motion.model import DCTFormer, WorldPredictor
from services.motion.model_config import MotionModelConfig
from services.motion.reduced_model import MotionReducedModel, full_backbone_reduction
from shared.slu import (
    IdentitySketch,
    ModuleReduction,
    ParamTable,
    SluBasis,
    SluScorer,
    Srft,
    build_basis,
    ggn_vp,
    jacobian,
    sketched_lanczos,
)

torch.set_num_threads(1)


def mlp(d_in: int, hidden: int, d_out: int, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(d_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, d_out)).double().eval()


def reduction(net: nn.Module, t: int) -> ModuleReduction:
    return ModuleReduction(net, lambda y: y, t, name="mlp")


def dense_ggn(model: ModuleReduction, x: torch.Tensor) -> torch.Tensor:
    jac = jacobian(model, (x,))
    return torch.einsum("bti,btj->ij", jac, jac)


def exact_scores(jac: torch.Tensor, g: torch.Tensor, k: int) -> np.ndarray:
    _, vec = torch.linalg.eigh(g)
    u = vec[:, -k:]
    return (jac.square().sum((1, 2)) - (jac @ u).square().sum((1, 2))).numpy()


def test_ggn_vp_equals_jtjv() -> None:
    model = reduction(mlp(3, 16, 2, 0), 2)
    x = torch.randn(40, 3, dtype=torch.float64)
    p = ParamTable.of(model.params).size
    v = torch.randn(p, dtype=torch.float64)
    got = ggn_vp(model, [(x[:25],), (x[25:],)], v)
    want = dense_ggn(model, x) @ v
    assert torch.allclose(got, want, rtol=1e-9, atol=1e-9)


def test_jacobian_matches_finite_differences() -> None:
    model = reduction(mlp(3, 8, 2, 1), 2)
    x = torch.randn(2, 3, dtype=torch.float64)
    table = ParamTable.of(model.params)
    theta = table.flatten(model.params)
    jac = jacobian(model, (x,))
    for i in (0, 7, table.size - 1):
        e = torch.zeros_like(theta)
        e[i] = 1e-6
        fd = (model.forward(table.unflatten(theta + e), x) - model.forward(table.unflatten(theta - e), x)) / 2e-6
        assert torch.allclose(jac[:, :, i], fd, atol=1e-7)


def test_lanczos_top_ritz_values_match_eigh() -> None:
    model = reduction(mlp(2, 10, 2, 2), 2)
    x = torch.randn(200, 2, dtype=torch.float64)
    g = dense_ggn(model, x).numpy()
    p = g.shape[0]
    res = sketched_lanczos(lambda v: g @ v, p, 40, IdentitySketch(p), seed=0, progress=False)
    from scipy.linalg import eigh_tridiagonal

    ritz = np.sort(eigh_tridiagonal(res.alpha, res.beta[:-1], eigvals_only=True))[::-1]
    distinct = [ritz[0]]  # plain Lanczos repeats converged values ("ghosts"): merge them
    for r in ritz[1:]:
        if abs(r - distinct[-1]) > 1e-4 * ritz[0]:
            distinct.append(r)
    exact = np.sort(np.linalg.eigvalsh(g))[::-1]
    # Every top-5 eigenvalue has converged to a Ritz value (a half-converged ghost can sit between
    # them, depending on the CPU's float rounding, so the match is by value, not by position).
    for e in exact[:5]:
        assert np.min(np.abs(ritz - e)) <= 1e-5 * e
    assert ritz[0] <= exact[0] * (1 + 1e-9)
    assert len(distinct) < len(ritz)  # the ghosts the SVD step of sketched_basis has to merge


def test_identity_sketch_equals_exact_eigenspace_score() -> None:
    model = reduction(mlp(2, 12, 2, 3), 2)
    x = torch.randn(300, 2, dtype=torch.float64)
    g = dense_ggn(model, x)
    basis = build_basis(model, [(x,)], k=30, s=None, seed=0, keep_frac=0.9, progress=False)
    test = torch.randn(80, 2, dtype=torch.float64) * 2.0
    jac = jacobian(model, (test,))
    got = SluScorer(model, basis).score_jacobian(jac).numpy()
    want = exact_scores(jac, g, basis.u_s.shape[1])
    # Plain (un-reorthogonalised) Lanczos: the kept subspace is close to, not equal to, the top one.
    assert np.corrcoef(got, want)[0, 1] > 0.97
    assert np.all(got >= -1e-9)  # an orthonormal projection never exceeds ||J||^2


def test_srft_adjoint_and_norm() -> None:
    sk = Srft(p=1000, s=300, seed=4)
    rng = np.random.default_rng(0)
    x, y = rng.standard_normal(1000), rng.standard_normal(300)
    assert math.isclose(float(sk.apply(x) @ y), float(x @ sk.adjoint(y)), rel_tol=1e-9)
    norms = [np.linalg.norm(Srft(1000, 600, seed).apply(x)) ** 2 / np.linalg.norm(x) ** 2 for seed in range(30)]
    assert abs(np.mean(norms) - 1.0) < 0.05  # E||Sx||^2 = ||x||^2


def _toy(seed: int = 5) -> tuple[ModuleReduction, torch.Tensor, torch.Tensor]:
    """A 2-output regression net (p = 4,418) trained briefly on two clusters."""
    net = mlp(2, 64, 2, seed)
    torch.manual_seed(seed)
    x = torch.cat([torch.randn(300, 2, dtype=torch.float64) * 0.3 - 1.0,
                   torch.randn(300, 2, dtype=torch.float64) * 0.3 + 1.0])
    y = torch.stack([torch.sin(2 * x[:, 0]), torch.cos(x[:, 1])], 1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(200):
        opt.zero_grad()
        ((net(x) - y) ** 2).mean().backward()
        opt.step()
    test = torch.cat([torch.randn(30, 2, dtype=torch.float64) * 0.3 - 1.0, torch.randn(30, 2, dtype=torch.float64) * 2.5])
    return reduction(net.eval(), 2), x, test


def test_sketched_scores_agree_with_dense_oracle() -> None:
    """Must-show: the sketched SLU score tracks the unsketched dense oracle (Pearson >= 0.95)."""
    model, x, test = _toy()
    batches = [(x[:300],), (x[300:],)]
    dense = build_basis(model, batches, k=10, s=None, seed=0, progress=False)
    sketched = build_basis(model, batches, k=10, s=2000, seed=0, progress=False)
    jac = jacobian(model, (test,))
    d = SluScorer(model, dense).score_jacobian(jac).numpy()
    sk = SluScorer(model, sketched)
    s_paper = sk.score_jacobian(jac).numpy()
    s_resid = sk.score_jacobian(jac, "residual").numpy()
    assert np.corrcoef(s_paper, d)[0, 1] >= 0.95
    assert np.corrcoef(s_resid, d)[0, 1] >= 0.95
    # The folded online path and the SRFT path compute the same number.
    assert np.allclose(sk.score_jacobian(jac, "sketch").numpy(), s_paper, rtol=1e-4, atol=1e-6 * np.abs(d).max())


def test_sketch_error_shrinks_with_s() -> None:
    model, x, test = _toy(6)
    batches = [(x,)]
    jac = jacobian(model, (test,))
    d = SluScorer(model, build_basis(model, batches, k=10, s=None, seed=1, progress=False)).score_jacobian(jac).numpy()
    errs = []
    for s in (200, 4000):
        e = [np.abs(SluScorer(model, build_basis(model, batches, k=10, s=s, seed=seed, progress=False))
                    .score_jacobian(jac).numpy() - d).mean() for seed in (1, 2)]
        errs.append(float(np.mean(e)))
    assert errs[1] < 0.6 * errs[0]


def test_gap_and_far_inputs_score_higher() -> None:
    """1-D regression trained on [-2,-1] and [1,2]: the gap and far outside score above the data."""
    torch.manual_seed(0)
    net = mlp(1, 32, 1, 7)
    x = torch.cat([torch.rand(200, 1) - 2.0, torch.rand(200, 1) + 1.0]).double()
    y = torch.sin(3 * x)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        ((net(x) - y) ** 2).mean().backward()
        opt.step()
    model = reduction(net.eval(), 1)
    sc = SluScorer(model, build_basis(model, [(x,)], k=20, s=None, seed=0, progress=False))
    inside = sc.score(torch.cat([torch.linspace(-1.9, -1.1, 20), torch.linspace(1.1, 1.9, 20)]).double()[:, None])
    gap = sc.score(torch.linspace(-0.3, 0.3, 10).double()[:, None])
    far = sc.score(torch.tensor([[-6.0], [6.0]]).double())
    assert np.median(gap) > np.quantile(inside, 0.9)
    assert far.min() > np.quantile(inside, 0.9)


def test_artefact_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    model, x, test = _toy(8)
    basis = build_basis(model, [(x,)], k=8, s=1500, seed=3, progress=False, extra={"note": "t"})
    path = tmp_path / "slu_toy.pt"
    basis.save(path)
    loaded = SluBasis.load(path)
    assert loaded.hyper["note"] == "t" and loaded.hyper["k"] == 8 and (tmp_path / "slu_toy.json").is_file()
    a, b = SluScorer(model, basis).score(test), SluScorer(model, loaded).score(test)
    assert np.allclose(a, b, rtol=1e-4, atol=1e-6 * np.abs(a).max())
    other = reduction(mlp(2, 32, 2, 0), 2)
    with pytest.raises(ValueError, match="p="):
        SluScorer(other, loaded)


# --------------------------------------------------------------------------- the motion model
def _core(seed: int = 0, tiny: bool = False, velocity_residual: bool = False, readout_offset: int = 0) -> DCTFormer:
    torch.manual_seed(seed)
    cfg = (MotionModelConfig(d_model=8, ff_dim=8, mlp_hidden=8, heads=2, blocks=1, head_hidden=8, dct_k=12,
                             low_tokens=4) if tiny else MotionModelConfig(d_model=32, ff_dim=64, mlp_hidden=48, heads=2,
                                                                          velocity_residual=velocity_residual,
                                                                          readout_offset=readout_offset))
    core = DCTFormer(cfg).eval()
    with torch.no_grad():
        for p in core.parameters():
            p.add_(0.05 * torch.randn_like(p))  # out layer is zero-initialised: make J non-trivial
    return core


def _windows(b: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    walk = torch.cumsum(0.01 * torch.randn(b, 50, 1, 3, generator=g), 1)
    poses = walk + 0.3 * torch.randn(b, 1, 13, 3, generator=g) + torch.tensor([1.5, 0.0, 1.0])
    covs = torch.eye(3).mul(1e-4).expand(b, 50, 13, 3, 3).contiguous()
    return poses, covs, torch.ones(b, 50)


@pytest.mark.parametrize(("velocity_residual", "readout_offset"), [(False, 0), (True, 0), (False, 2)])
def test_reduced_motion_model_parity_and_analytic_jacobian(velocity_residual: bool, readout_offset: int) -> None:
    core = _core(velocity_residual=velocity_residual, readout_offset=readout_offset)
    if velocity_residual:
        assert bool((core.velocity_gain != 0).all())  # the ramp term is live in the parity check
        with torch.no_grad():
            core.velocity_shrink[4] = 0.1  # and its noise shrinkage at the reduced step
    rm = MotionReducedModel(core)
    x = _windows(3, 0)
    batch = rm.prepare(*x)
    ref = WorldPredictor(core)(*x)[0][:, rm.step, list(rm.joints)].flatten(1)
    assert rm.step == 4 and rm.out_dim == 9
    assert torch.allclose(rm.forward(rm.params, *batch), ref, atol=1e-5)
    analytic = jacobian(rm, batch)
    auto = _autodiff_jacobian(rm, batch)
    assert torch.allclose(analytic, auto, atol=1e-5, rtol=1e-4)
    basis = build_basis(rm, [batch], k=6, s=800, seed=0, progress=False)
    sc = SluScorer(rm, basis)
    assert torch.allclose(sc.score_factors(rm.factors(*batch)), sc.score_jacobian(analytic), rtol=1e-4, atol=1e-6)


def _autodiff_jacobian(rm: MotionReducedModel, batch: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """torch.func Jacobian of the same forward (the oracle of the hand-written factors)."""

    class Plain:
        name, out_dim, params = rm.name, rm.out_dim, rm.params
        prepare, forward = rm.prepare, rm.forward

    return jacobian(Plain(), batch)  # type: ignore[arg-type]


def test_full_backbone_forward_ad_through_attention() -> None:
    """Pitfall regression: forward-mode AD through SDPA works (math backend) for the whole backbone."""
    core = _core(1, tiny=True)
    fb = full_backbone_reduction(core)
    x = _windows(1, 1)
    p = ParamTable.of(fb.params).size
    v = torch.randn(p, generator=torch.Generator().manual_seed(0))
    gv = ggn_vp(fb, [x], v)
    jac = jacobian(fb, x).double()
    assert torch.allclose(gv, torch.einsum("bti,btj,j->i", jac, jac, v.double()), rtol=1e-3, atol=1e-4)


def test_online_hook_nan_is_ood(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from services.motion.slu_motion import MotionSluScorer

    core = _core(2)
    rm = MotionReducedModel(core)
    basis = build_basis(rm, [rm.prepare(*_windows(20, 2))], k=5, s=600, seed=0, progress=False)
    hook = MotionSluScorer(core, basis)
    p, c, _ = _windows(1, 3)
    s = hook(p[0].double().numpy(), c[0].double().numpy())
    assert math.isfinite(s)
    expect = float(SluScorer(rm, basis).score(p, c, torch.ones(1, 50))[0])
    assert math.isclose(s, expect, rel_tol=1e-4, abs_tol=1e-6)
    bad = p[0].double().numpy().copy()
    bad[3, 2, 1] = np.nan
    assert math.isnan(hook(bad, c[0].double().numpy()))


def test_service_slu_model_picks_the_linearised_network(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """--slu-model: SLU_mot linearises that network (the sentinel), not the predictor; a basis built for
    one network is refused for the other (the sha256 check), so a mismatch can never score silently."""
    from services.motion.config import MotionSettings
    from services.motion.slu_motion import slu_from_settings
    from shared.ood_threshold import calibrate_threshold
    from shared.slu import sha256_file

    paths = {}
    for name, seed in (("predictor", 3), ("sentinel", 4)):
        core = _core(seed)
        paths[name] = tmp_path / f"{name}.pt"
        torch.save({"model": core.state_dict(), "model_config": core.cfg.model_dump()}, paths[name])
    sentinel = _core(4)
    rm = MotionReducedModel(sentinel)
    basis = build_basis(rm, [rm.prepare(*_windows(20, 5))], k=5, s=600, seed=0, progress=False,
                        extra={"motion_model_sha256": sha256_file(paths["sentinel"])})
    basis.save(tmp_path / "slu_sentinel.pt")
    basis_id = f"slu_sentinel.pt:{sha256_file(tmp_path / 'slu_sentinel.pt')[:16]}"
    thr = calibrate_threshold(np.linspace(0.0, 1.0, 40), 0.05, scorer_id=basis_id, calibration="t")
    thr.save(tmp_path / "slu_sentinel_tau.json")
    spec = "services.motion.slu_motion:slu_from_settings"
    scorer = slu_from_settings(MotionSettings(slu=spec, model_path=str(paths["predictor"]),
                                              slu_model=str(paths["sentinel"]),
                                              slu_artefact=str(tmp_path / "slu_sentinel.pt")))
    assert all(torch.equal(a, b) for a, b in zip(scorer.core.state_dict().values(), sentinel.state_dict().values(),
                                                  strict=True))
    assert scorer.tau == thr
    p, c, _ = _windows(1, 6)
    expect = float(SluScorer(rm, basis).score(p, c, torch.ones(1, 50))[0])
    assert math.isclose(scorer(p[0].double().numpy(), c[0].double().numpy()), expect, rel_tol=1e-4, abs_tol=1e-6)
    with pytest.raises(ValueError, match="another motion model"):
        slu_from_settings(MotionSettings(slu=spec, model_path=str(paths["predictor"]),
                                         slu_artefact=str(tmp_path / "slu_sentinel.pt")))
    # --slu-tau: another tau artefact for the same basis is taken; one made for another basis is refused
    chain = thr.model_copy(update={"tau": 7.5, "calibration": "another input chain"})
    chain.save(tmp_path / "chain_tau.json")
    sentinel_settings = {"slu": spec, "slu_model": str(paths["sentinel"]), "slu_artefact": str(tmp_path / "slu_sentinel.pt")}
    assert slu_from_settings(MotionSettings(**sentinel_settings, slu_tau=str(tmp_path / "chain_tau.json"))).tau == chain
    chain.model_copy(update={"scorer_id": "slu_mot.pt:0123456789abcdef"}).save(tmp_path / "other_tau.json")
    with pytest.raises(ValueError, match="calibrated for scorer"):
        slu_from_settings(MotionSettings(**sentinel_settings, slu_tau=str(tmp_path / "other_tau.json")))
    with pytest.raises(FileNotFoundError):
        slu_from_settings(MotionSettings(**sentinel_settings, slu_tau=str(tmp_path / "missing.json")))


def test_kept_directions_are_exact_and_the_best_converged() -> None:
    """``kept`` keeps exactly that many directions (⌊keep_frac k⌋ rounds 15/22 * 22 down to 14), and the top
    directions of a longer Lanczos run span the top eigenspace better than 0.9 k of a short one."""
    model = reduction(mlp(3, 12, 2, 5), 2)
    x = torch.randn(300, 3, dtype=torch.float64)
    assert math.floor((15 / 22) * 22) == 14  # the float rounding the explicit count avoids
    basis = build_basis(model, [(x,)], k=22, s=None, seed=0, kept=15, progress=False)
    assert basis.u_s.shape[1] == 15 and basis.hyper["k_kept"] == 15
    g = dense_ggn(model, x)
    top = torch.linalg.eigh(g)[1][:, -9:].numpy()

    def captured(u: np.ndarray) -> float:  # mean squared cosine between span(u) and the top-9 eigenspace
        q, _ = np.linalg.qr(u)
        return float(np.square(top.T @ q).sum() / top.shape[1])

    short = build_basis(model, [(x,)], k=10, s=None, seed=0, progress=False)  # 9 kept of 10 steps
    long = build_basis(model, [(x,)], k=60, s=None, seed=0, kept=9, progress=False)
    assert short.u_s.shape[1] == long.u_s.shape[1] == 9
    assert captured(long.u_s) > captured(short.u_s)
    assert captured(long.u_s) > 0.99


def test_calibrate_after_a_rebuild_ignores_the_stale_tau(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A rebuilt basis leaves the old tau artefact naming the old basis: the online loader refuses it, and
    ``calibrate`` (slu_motion all) must not load it, only replace it."""
    from services.motion import slu_motion
    from shared.ood_threshold import OodThreshold, calibrate_threshold
    from shared.slu import sha256_file

    core = _core(7)
    model_path = tmp_path / "m.pt"
    torch.save({"model": core.state_dict(), "model_config": core.cfg.model_dump()}, model_path)
    rm = MotionReducedModel(core)
    basis = build_basis(rm, [rm.prepare(*_windows(20, 8))], k=5, s=600, seed=0, progress=False,
                        extra={"motion_model_sha256": sha256_file(model_path)})
    basis_path = tmp_path / "b.pt"
    basis.save(basis_path)
    tau_path = tmp_path / "b_tau.json"
    stale = calibrate_threshold(np.linspace(0, 1, 40), 0.05, scorer_id="b.pt:0000000000000000", calibration="old")
    stale.save(tau_path)
    with pytest.raises(ValueError, match="recalibrate"):
        slu_motion.build_slu_scorer(model_path, basis_path)
    assert slu_motion.build_slu_scorer(model_path, basis_path, with_tau=False).tau is None
    monkeypatch.setattr(slu_motion, "sample_windows", lambda subjects, n, seed, length, data_dir=None:
                        _windows(n, seed)[0].numpy())
    thr = slu_motion.calibrate(model_path, basis_path, tau_path, n=30, seed=0)
    assert OodThreshold.load(tau_path) == thr and thr.scorer_id == slu_motion.basis_id(basis_path)
    assert slu_motion.build_slu_scorer(model_path, basis_path).tau == thr
