"""SLU_mot variants on held-out S11 only (never S5): which linearisation / normalisation separates
time-shuffled windows? Offline exploration for bench_ood's extra rows (writes bench/results/ood_variants.json).

Variants (all the local-ensemble projection score ||J||^2 - ||J U||^2, dense U from identity-sketch
Lanczos over the same S1/S6-S9 GGN windows): readout parameters (the shipped SLU_mot), readout +
velocity/pose embeddings (generic torch.func path, slower), the embeddings alone (``pose_embed``,
``vel+pose_embed``: parameters that see the input before any LayerNorm), and the per-sample normalised score
(||J||^2 - ||J U||^2) / ||J||^2 (fraction of the Jacobian outside the data-constrained subspace), and
a different reduced output (log predicted variances, covariance-head parameters), and ``backbone``
(every backbone parameter, services.motion.reduced_model.full_backbone_reduction). Rows are keyed
``<variant>_k<k>[_n<n>][_<tag>]`` (rows without the k suffix: k = 100; a tag names a model other than
the shipped one, ``--model``); results merge into the json.
``python -m bench.ood_variants [--variants readout --n 600 --k 100]``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from bench.bench_ood import auroc, shuffled
from services.motion.learned_predictor import DEFAULT_MODEL_PATH, load_model
from services.motion.model import WorldPredictor
from services.motion.reduced_model import MotionReducedModel, full_backbone_reduction, reduced_step
from services.motion.slu_motion import CAL_SUBJECTS, GGN_SUBJECTS, batches_of, estimated_inputs, sample_windows
from shared.slu import ModuleReduction, SluScorer, build_basis, jacobian

OUT = Path(__file__).resolve().parent / "results" / "ood_variants.json"


def embed_reduction(core, extra: tuple[str, ...], readout: bool = True) -> ModuleReduction:
    wp = WorldPredictor(core.eval()).eval()
    st = reduced_step(core.k_pred)
    sel = list(MotionReducedModel(core, script=False).joints)
    names = (["core." + n for n in MotionReducedModel.PARAM_NAMES] if readout else []) + ["core." + n for n in extra]
    return ModuleReduction(wp, lambda out: out[0][:, st, sel].flatten(1), 3 * len(sel), names,
                           name=("readout+" if readout else "") + "+".join(extra))


def cov_head_reduction(core) -> ModuleReduction:
    """A different reduced output: log predicted variances (x, y, z) of head + wrists at the reduced step,
    linearised over the covariance head's parameters (its input is the detached trunk features plus
    displacement and speed cues)."""
    wp = WorldPredictor(core.eval()).eval()
    st = reduced_step(core.k_pred)
    sel = list(MotionReducedModel(core, script=False).joints)
    names = ["core." + n for n, _ in core.named_parameters() if n.startswith(("head_token", "head_mlp"))]

    def select(out):
        var = torch.diagonal(out[1][:, st, sel], dim1=-2, dim2=-1)
        return torch.log(var).flatten(1).float()

    return ModuleReduction(wp, select, 3 * len(sel), names, name="cov_head_logvar")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=600, help="GGN windows")
    ap.add_argument("--n-eval", type=int, default=400, help="S11 ID and shuffled windows each")
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--variants", default="readout,readout+vel_embed,readout+vel+pose_embed,cov_head")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL_PATH, help="motion model (a candidate, before shipping)")
    ap.add_argument("--out", type=Path, default=OUT, help="json the rows merge into")
    ap.add_argument("--tag", default=None, help="row-name suffix for another model (default: its file stem)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    core = load_model(args.model)
    k_in = core.cfg.k_in
    ggn = estimated_inputs(sample_windows(GGN_SUBJECTS, args.n, 0, k_in), 0)
    obs = sample_windows(CAL_SUBJECTS, args.n_eval, 99, k_in)
    idx = estimated_inputs(obs, 98)
    shf = estimated_inputs(shuffled(obs, np.random.default_rng(97)), 96)
    res: dict[str, dict[str, float]] = {}
    variants = {"readout": MotionReducedModel(core), "readout+vel_embed": embed_reduction(core, ("vel_embed.weight", "vel_embed.bias")),
                "readout+vel+pose_embed": embed_reduction(core, ("vel_embed.weight", "vel_embed.bias",
                                                                 "embed.0.weight", "embed.0.bias")),
                "cov_head": cov_head_reduction(core), "backbone": full_backbone_reduction(core),
                "pose_embed": embed_reduction(core, ("embed.0.weight", "embed.0.bias"), readout=False),
                "vel+pose_embed": embed_reduction(core, ("vel_embed.weight", "vel_embed.bias", "embed.0.weight",
                                                         "embed.0.bias"), readout=False)}
    variants = {k: v for k, v in variants.items() if k in args.variants.split(",")}
    for name, rm in variants.items():
        t0 = time.perf_counter()
        basis = build_basis(rm, batches_of(rm, ggn, 200), k=args.k, s=None, seed=0, progress=False)
        sc = SluScorer(rm, basis)
        t_build = time.perf_counter() - t0

        def scores(x):
            j = torch.cat([jacobian(rm, rm.prepare(*(t[lo:lo + 50] for t in x))) for lo in range(0, int(x[0].shape[0]), 50)])
            tot = j.square().sum((1, 2)).double()
            paper = sc.score_jacobian(j, "paper").double()
            return paper.numpy(), (paper / tot).numpy(), tot.numpy()

        t1 = time.perf_counter()
        a, b = scores(idx), scores(shf)
        t_score = (time.perf_counter() - t1) / (2 * args.n_eval)
        name = f"{name}_k{args.k}" + ("" if args.n == 600 else f"_n{args.n}")
        if args.tag or args.model.resolve() != Path(DEFAULT_MODEL_PATH).resolve():
            name += f"_{args.tag or args.model.stem}"
        res[name] = {"p": basis.p, "k": args.k, "n_ggn": args.n, "auroc_shuffled_s11": auroc(a[0], b[0]),
                     "auroc_shuffled_s11_normalised": auroc(a[1], b[1]), "auroc_shuffled_s11_jac_norm": auroc(a[2], b[2]),
                     "build_s": round(t_build, 1), "score_ms_per_window_offline": round(1e3 * t_score, 2),
                     "model": args.model.name if args.tag is None else f"{args.tag} ({args.model})"}
        print(name, res[name], flush=True)
    res["setup"] = {"ggn": f"{GGN_SUBJECTS}, n_ggn windows (per row; 600 where a row has no n_ggn)",
                    "eval": f"{CAL_SUBJECTS} n={args.n_eval} ID + shuffled", "k": "per row",
                    "sketch": "identity (dense)", "note": "tuning set: S11 only, never S5"}
    old = json.loads(args.out.read_text()) if args.out.is_file() else {}
    args.out.write_text(json.dumps({**old, **res}, indent=2) + "\n")


if __name__ == "__main__":
    main()
