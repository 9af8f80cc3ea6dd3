"""bench-ood's pass over every window (no data needed: synthetic sequences)."""
import numpy as np
import torch

from bench.bench_ood import auroc, fpr_at_tpr, von_neumann_ratio
from bench.ood_population import (
    SETS,
    false_alarms_by_action,
    population_metrics,
    population_scores,
    window_actions,
)
from services.motion.windows import Sequence, WindowBank


def _sequences() -> list[Sequence]:
    rng = np.random.default_rng(0)
    out = []
    for i, n in enumerate((170, 230, 60)):  # the last one is too short for a 3x window of 50 frames
        pos = np.cumsum(rng.normal(0.0, 0.03, size=(n, 13, 3)), axis=0) + np.array([0.0, 0.0, 1.0])
        out.append(Sequence("S5", f"a{i}", 1, 0, pos.astype(np.float32)))
    return out


def test_every_window_is_scored_once_per_set_and_the_shuffle_is_real() -> None:
    seqs = _sequences()
    seen: list[int] = []

    def score_chunk(x: tuple[torch.Tensor, ...]) -> dict[str, np.ndarray]:
        seen.append(int(x[0].shape[0]))
        return {"vnr": von_neumann_ratio(x[0].double().numpy())}

    scores = population_scores(score_chunk, seqs, 50, speedup=3, noise_m=0.05, chunk=64)
    n, n_long = len(WindowBank(seqs, 50)), len(WindowBank(seqs, 150))
    assert (n, n_long) == (121 + 181 + 11, 21 + 81)
    assert set(scores) == set(SETS)
    assert [scores[s]["vnr"].size for s in SETS] == [n, n, n, n_long]
    assert max(seen) == 64  # chunked
    # the shuffled set is every window permuted in time: rougher than the same windows in order, each of them
    assert (scores["shuffled"]["vnr"] > scores["id"]["vnr"]).mean() > 0.95
    # reproducible: fixed seeds per chunk
    again = population_scores(score_chunk, seqs, 50, speedup=3, noise_m=0.05, chunk=64)
    for s in SETS:
        np.testing.assert_array_equal(again[s]["vnr"], scores[s]["vnr"])


def test_population_metrics_are_the_rates_at_tau_and_the_aurocs() -> None:
    rng = np.random.default_rng(1)
    scores = {"id": {"d": rng.normal(size=4000)}, "shuffled": {"d": rng.normal(2.0, size=3000)},
              "noisy": {"d": rng.normal(0.5, size=3000)}, "heldout_fast3x": {"d": rng.normal(1.0, size=2000)}}
    tau = 1.645
    r = population_metrics(scores, {"d": tau}, auroc, fpr_at_tpr)["d"]
    assert r["false_alarm_rate"] == (scores["id"]["d"] > tau).mean()
    assert abs(r["false_alarm_rate"] - 0.05) < 0.012
    assert r["auroc_shuffled"] == auroc(scores["id"]["d"], scores["shuffled"]["d"]) > r["auroc_heldout"] > r["auroc_noisy"]
    assert r["tpr_at_tau_shuffled"] == (scores["shuffled"]["d"] > tau).mean()
    assert (r["n_id"], r["n_shuffled"], r["n_heldout"]) == (4000, 3000, 2000)


def test_window_actions_label_every_window_in_bank_order() -> None:
    seqs = _sequences()
    labels = window_actions(seqs, 50)
    assert labels.size == len(WindowBank(seqs, 50))
    assert labels.tolist() == ["a0"] * 121 + ["a1"] * 181 + ["a2"] * 11
    rates = false_alarms_by_action(np.r_[np.zeros(121), np.ones(181), np.zeros(11)], labels, 0.5)
    assert rates == {"a0": 0.0, "a1": 1.0, "a2": 0.0}
