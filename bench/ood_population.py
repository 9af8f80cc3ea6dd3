"""bench-ood on every S5 window, not a subsample: the headline false-alarm rate and AUROCs.

Why: on 1,000 seeded windows a false-alarm rate near 7 % has a binomial standard error of ~0.8 points,
as wide as half the band the issue asks for (eps_OOD +- 2 points). Scoring the whole S5 population (every
stride-1 deployment window, both 25 fps phases) removes the window-sampling error; what is left is the
simulated triangulation noise, one draw per window. Overlapping windows are not independent, so the figure
is the population value, not a larger i.i.d. sample. Each OOD set is built from every window the same way
bench-ood builds it from the subsample (shuffled frames, extra noise, 3x playback of every long window).
"""
from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch
from tqdm import tqdm

from services.motion.slu_motion import estimated_inputs
from services.motion.windows import Sequence, WindowBank

Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
ScoreChunk = Callable[[Inputs], dict[str, np.ndarray]]
SETS = ("id", "shuffled", "noisy", "heldout_fast3x")


def all_windows(bank: WindowBank, chunk: int) -> Iterator[np.ndarray]:
    """Every window of ``bank`` [<= chunk, length, J, 3], in bank order."""
    for lo in range(0, len(bank), chunk):
        yield bank.gather(np.arange(lo, min(lo + chunk, len(bank))))


def window_actions(sequences: list[Sequence], length: int) -> np.ndarray:
    """The H3.6M action of every window of ``WindowBank(sequences, length)``, in bank order."""
    return np.concatenate([[s.action] * max(s.positions.shape[0] - length + 1, 0) for s in sequences])


def false_alarms_by_action(id_scores: np.ndarray, actions: np.ndarray, tau: float) -> dict[str, float]:
    """Where the false alarms come from: the rate at tau per action (conformal calibration holds on
    average over the calibration subject's mix, not per action)."""
    return {a: float((id_scores[actions == a] > tau).mean()) for a in sorted(set(actions.tolist()))}


def population_scores(score_chunk: ScoreChunk, sequences: list[Sequence], k_in: int, *, speedup: int,
                      noise_m: float, chunk: int = 2048, seed: int = 100) -> dict[str, dict[str, np.ndarray]]:
    """Scores per set and detector over every window of ``sequences`` (``load_sequences(S5, "deployment")``);
    seeds are fixed per chunk, so a rerun reproduces every figure."""
    out: dict[str, dict[str, list[np.ndarray]]] = {s: {} for s in SETS}

    def add(name: str, x: Inputs) -> None:
        for det, v in score_chunk(x).items():
            out[name].setdefault(det, []).append(v)

    bank = WindowBank(sequences, k_in)
    with tqdm(total=len(bank), desc="bench-ood every S5 window (id, shuffled, noisy)", unit="win") as bar:
        for c, obs in enumerate(all_windows(bank, chunk)):
            rng = np.random.default_rng((seed, c))
            gen = torch.Generator().manual_seed(seed * 100_003 + c)
            add("id", estimated_inputs(obs, seed + 4 * c))
            shuffled = np.stack([w[rng.permutation(w.shape[0])] for w in obs])
            add("shuffled", estimated_inputs(shuffled, seed + 4 * c + 1))
            noisy = estimated_inputs(obs, seed + 4 * c + 2)
            add("noisy", (noisy[0] + noise_m * torch.randn(noisy[0].shape, generator=gen), noisy[1], noisy[2]))
            bar.update(obs.shape[0])
    long_bank = WindowBank(sequences, k_in * speedup)
    with tqdm(total=len(long_bank), desc=f"bench-ood every S5 window ({speedup}x playback)", unit="win") as bar:
        for c, long in enumerate(all_windows(long_bank, chunk)):
            add("heldout_fast3x", estimated_inputs(np.ascontiguousarray(long[:, ::speedup]), seed + 4 * c + 3))
            bar.update(long.shape[0])
    return {s: {d: np.concatenate(v) for d, v in dets.items()} for s, dets in out.items()}


def population_metrics(scores: dict[str, dict[str, np.ndarray]], taus: dict[str, float],
                       auroc: Callable[[np.ndarray, np.ndarray], float],
                       fpr_at_tpr: Callable[[np.ndarray, np.ndarray], float]) -> dict[str, dict[str, float]]:
    """Per detector: false-alarm rate at its (S11) tau on every ID window, AUROC / FPR95 / caught per OOD set."""
    res: dict[str, dict[str, float]] = {}
    for det, tau in taus.items():
        idv = scores["id"][det]
        r = {"false_alarm_rate": float((idv > tau).mean()), "n_id": float(idv.size)}
        for ood in SETS[1:]:
            o = scores[ood][det]
            key = ood.split("_")[0]
            r[f"auroc_{key}"] = auroc(idv, o)
            r[f"fpr95_{key}"] = fpr_at_tpr(idv, o)
            r[f"tpr_at_tau_{key}"] = float((o > tau).mean())
            r[f"n_{key}"] = float(o.size)
        res[det] = r
    return res
