"""The bench-ood metrics and reference statistic (no data needed)."""
import numpy as np

from bench.bench_ood import auroc, plot_shuffle_by_speed, shuffled, von_neumann_ratio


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
