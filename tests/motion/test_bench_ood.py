"""The bench-ood metrics and reference statistic (no data needed)."""
import numpy as np
import torch

from bench.bench_ood import auroc, future_sets, plot_shuffle_by_speed, shuffled, von_neumann_ratio, window_misses
from services.motion.conformal import make_artefact


def test_auroc_is_the_mann_whitney_probability_with_ties_half() -> None:
    assert auroc(np.array([0.0, 1.0]), np.array([2.0, 3.0])) == 1.0
    assert auroc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 0.0
    assert auroc(np.array([1.0]), np.array([1.0])) == 0.5
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=300), rng.normal(0.5, size=200)
    assert auroc(a, b) == (b[:, None] > a[None]).mean() + 0.5 * (b[:, None] == a[None]).mean()


def test_von_neumann_ratio_separates_smooth_from_time_shuffled_windows() -> None:
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 2.0, 50)[None, :, None, None]
    amp = rng.uniform(0.05, 0.5, size=(64, 1, 13, 3))
    smooth = amp * np.sin(2.0 * t + rng.uniform(0, 6, size=(64, 1, 13, 3)))
    ratio_smooth = von_neumann_ratio(smooth)
    ratio_shuffled = von_neumann_ratio(shuffled(smooth, rng))
    assert ratio_smooth.max() < 0.05
    # a randomly permuted sequence: E[sum of squared steps] = 2 x the squared spread, so ratio ~ 2
    assert abs(np.median(ratio_shuffled) - 2.0) < 0.3
    # invariant to translation and scale of the window
    np.testing.assert_allclose(von_neumann_ratio(3.0 * smooth + 1.0), ratio_smooth, rtol=1e-9)


def test_shuffle_plot_is_written(tmp_path) -> None:
    rng = np.random.default_rng(2)
    scores = {k: {"slu_mot": rng.lognormal(size=50), "von_neumann_ratio": rng.uniform(0, 2, 50)}
              for k in ("id", "shuffled")}
    out = tmp_path / "ood_scores.png"
    plot_shuffle_by_speed(scores, {"slu_mot": 1.0, "von_neumann_ratio": 1.0}, np.arange(50) % 5,
                          np.linspace(0, 1, 6), out)
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"


def test_future_sets_keep_the_real_continuation_of_each_window() -> None:
    rng = np.random.default_rng(3)
    long = np.cumsum(rng.normal(0.0, 0.01, size=(4, 60 * 3, 13, 3)), axis=1) + np.array([0.0, 0.0, 1.0])
    sets = future_sets(long, 50, 3, np.random.default_rng(4), 0.05, torch.Generator().manual_seed(5))
    assert set(sets) == {"id", "shuffled", "noisy", "heldout_fast3x"}
    for name in ("id", "shuffled", "noisy"):  # normal speed: the last 60 frames, future = their last 10
        np.testing.assert_array_equal(sets[name][1], long[:, -10:])
        assert tuple(sets[name][0][0].shape) == (4, 50, 13, 3)
    np.testing.assert_array_equal(sets["heldout_fast3x"][1], long[:, ::3][:, 50:])
    # the shuffled inputs are not in time order: far rougher than the ID inputs of the same windows
    assert von_neumann_ratio(sets["shuffled"][0][0].numpy()).min() > von_neumann_ratio(sets["id"][0][0].numpy()).max()


class _LastFramePredictor:
    """Stand-in predictor: mu = last input frame at every step, Sigma = (5 cm)^2 I."""

    def __call__(self, poses: torch.Tensor, covs: torch.Tensor, valid: torch.Tensor):
        mu = poses[:, -1:].expand(-1, 10, -1, -1)
        return mu, (0.05**2 * torch.eye(3, dtype=torch.float64)).expand(*mu.shape[:-1], 3, 3)


def test_window_misses_flags_a_window_when_any_joint_step_leaves_its_sphere() -> None:
    art = make_artefact(np.full((10, 13), 2.0), epsilon=0.01, calibrator="max_score", n_windows=1, n_sequences=1,
                        dt_s=0.04, data={}, protocol="test", model_id="m", model_sha256="0" * 64)
    poses = torch.zeros(3, 50, 13, 3)
    x = (poses, torch.zeros(3, 50, 13, 3, 3), torch.ones(3, 50))
    future = np.zeros((3, 10, 13, 3))
    future[1, 9, 4] = [0.0, 0.0, 0.11]  # radius 2 x 5 cm = 10 cm: 11 cm away is outside
    future[2, 0, 0] = [0.0, 0.09, 0.0]  # 9 cm: inside
    np.testing.assert_array_equal(window_misses(_LastFramePredictor(), art, x, future), [False, True, False])


def test_through_chain_renders_windows_as_the_live_service_gets_them() -> None:
    """The simulated camera + 2D detector + triangulation: same frames out (placed at the cell's replay
    spot), with the detector's noise and covariances; a shuffled window keeps its frames, in another order."""
    from bench.bench_ood import through_chain
    from services.motion.chain_calibration import SimulatedChain

    t = np.linspace(0.0, 2.0, 50)[:, None, None]
    base = np.array([[0.0, 0.0, 1.6], [0.1, 0.0, 1.4], [-0.1, 0.0, 1.4], [0.2, 0.0, 1.2], [-0.2, 0.0, 1.2],
                     [0.25, 0.0, 1.0], [-0.25, 0.0, 1.0], [0.1, 0.0, 0.95], [-0.1, 0.0, 0.95], [0.1, 0.0, 0.5],
                     [-0.1, 0.0, 0.5], [0.1, 0.0, 0.05], [-0.1, 0.0, 0.05]])
    walk = base[None] + np.array([0.4, 0.0, 0.0]) * t  # 13 joints walking along x at 0.4 m/s
    obs = np.stack([walk, walk + np.array([0.0, 0.3, 0.0])])
    chain = SimulatedChain("detector", seed=0)
    chain.pose2d = chain.pose2d.model_copy(update={"ood_rate": 0.0})
    from services.pose2d.simulated_detector import SimulatedDetector
    chain.detector = SimulatedDetector(chain.pose2d, chain.calib)
    (poses, covs, valid), kept, offsets = through_chain(chain, obs, np.random.default_rng(0), False, 0)
    assert kept.tolist() == [0, 1] and offsets.shape == (2, 3)
    assert poses.shape == (2, 50, 13, 3) and covs.shape == (2, 50, 13, 3, 3) and bool(valid.all())
    placed = obs + offsets[:, None, None]
    np.testing.assert_allclose(placed[:, -1, [7, 8], :2].mean(axis=1), [[2.0, 0.0], [2.0, 0.0]], atol=1e-12)
    err = np.linalg.norm(poses.numpy() - placed, axis=-1)
    assert 0.005 < float(np.median(err)) < 0.3  # noisy, but the same person in the same place
    (shuf, _, _), _, _ = through_chain(chain, obs, np.random.default_rng(0), True, 100)
    w = obs[0][np.random.default_rng(0).permutation(50)]  # the first window's frames in the drawn order
    placed_shuf = w - np.r_[w[-1, [7, 8], :2].mean(axis=0), 0.0] + np.array([2.0, 0.0, 0.0])
    assert float(np.median(np.linalg.norm(shuf.numpy()[0] - placed_shuf, axis=-1))) < 0.3
    assert float(np.median(np.linalg.norm(shuf.numpy()[0] - poses.numpy()[0], axis=-1))) > 0.1  # reordered
