"""Sketched Lanczos Uncertainty (SLU; Miani et al., NeurIPS 2024) for any torch module + input.

Why: the paper (Sec. III-D) rejects motion inputs whose linearised predictive variance lies outside
the directions the training data constrains. With J(x) in R^{t x p} the Jacobian of the reduced
outputs w.r.t. the linearised parameters and G = sum_i J_i^T J_i the GGN (regression, H = I):

    score(x) = ||J(x)||_F^2 - ||U_S^T S J(x)^T||_F^2          (the paper's, ``mode="paper"``)
    score(x) = ||S J(x)^T||_F^2 - ||U_S^T S J(x)^T||_F^2      (sketch-space residual, ``"residual"``)

S is a subsampled randomised trigonometric transform (SRFT, s x p) and U_S the orthonormalised sketch
of the top Ritz vectors of G from k steps of plain Lanczos that store only S v_i (memory 4p + s(k+1)).
An identity "sketch" gives the unsketched dense low-rank score (the test oracle).

Online, the paper's score only needs ||J A||_F^2 with A = S^T U_S (p x k'), folded once at load: the
same number as the sketch path without t SRFTs per query (docs/notes/slu_ood.md §2.2, §3).
Generic: anything implementing :class:`ReducedModel` can be scored. It lives in shared/ because two
services use it: motion (SLU_mot, services/motion/reduced_model.py) and pose2d (SLU_2D over the YOLO26-pose
head, services/pose2d/slu_2d.py).
"""
from __future__ import annotations

import json
import logging
import math
import resource
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import scipy.fft as sfft
import torch
from scipy.linalg import eigh_tridiagonal
from torch import nn
from torch.func import functional_call, jacrev, jvp, vjp, vmap
from torch.nn.attention import SDPBackend, sdpa_kernel
from tqdm import tqdm

from shared.artefacts import file_sha256 as sha256_file  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

Batch = tuple[torch.Tensor, ...]
ARTEFACT_VERSION = 1


# --------------------------------------------------------------------------- reduced models
@runtime_checkable
class ReducedModel(Protocol):
    """What SLU linearises: ``forward(θ, *batch) -> [B, t]`` at θ* = ``params``.

    ``prepare`` maps raw inputs to the batch (the frozen, non-linearised part of the network may run
    there, without gradients). ``jacobian`` may be provided for a fast analytic path; else
    :func:`jacobian` uses ``torch.func``.
    """

    name: str
    out_dim: int
    params: dict[str, torch.Tensor]

    def prepare(self, *inputs: torch.Tensor) -> Batch: ...

    def forward(self, params: dict[str, torch.Tensor], *batch: torch.Tensor) -> torch.Tensor: ...


class ModuleReduction:
    """Generic :class:`ReducedModel`: ``select(module(*inputs))`` over the named parameters.

    Every other parameter and buffer is held fixed. Use it for any torch module (e.g. a pose head).
    """

    def __init__(self, module: nn.Module, select: Callable[[Any], torch.Tensor], out_dim: int,
                 param_names: Sequence[str] | None = None, name: str = "module") -> None:
        self.module = module.eval()
        self.select = select
        self.out_dim = out_dim
        self.name = name
        named = dict(module.named_parameters())
        names = list(param_names) if param_names is not None else list(named)
        unknown = [n for n in names if n not in named]
        if unknown:
            raise ValueError(f"unknown parameters {unknown[:5]}")
        self.params = {n: named[n].detach() for n in names}
        self.frozen = {n: p.detach() for n, p in named.items() if n not in self.params}

    def prepare(self, *inputs: torch.Tensor) -> Batch:
        return tuple(inputs)

    def forward(self, params: dict[str, torch.Tensor], *batch: torch.Tensor) -> torch.Tensor:
        out = self.select(functional_call(self.module, {**self.frozen, **params}, batch))
        return out.reshape(out.shape[0], self.out_dim)


@dataclass(frozen=True)
class ParamTable:
    """Name -> (offset, shape) of the flattened parameter vector (order = dict order)."""

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    offsets: tuple[int, ...]
    size: int

    @classmethod
    def of(cls, params: dict[str, torch.Tensor]) -> "ParamTable":
        names = tuple(params)
        shapes = tuple(tuple(params[n].shape) for n in names)
        sizes = [math.prod(s) for s in shapes]
        offsets = tuple(int(o) for o in np.cumsum([0] + sizes[:-1]))
        return cls(names, shapes, offsets, int(sum(sizes)))

    def flatten(self, tensors: dict[str, torch.Tensor], lead: int = 0) -> torch.Tensor:
        """[*lead dims, p] from a dict whose tensors carry ``lead`` leading batch dims."""
        parts = [tensors[n].reshape(*tensors[n].shape[:lead], -1) for n in self.names]
        return torch.cat(parts, -1)

    def unflatten(self, vec: torch.Tensor) -> dict[str, torch.Tensor]:
        return {n: vec[o:o + math.prod(s)].reshape(s) for n, s, o in zip(self.names, self.shapes, self.offsets)}


@dataclass(frozen=True)
class Factor:
    """One parameter block of J [B, t, rows(, cols)] in factored form (why: the online projection
    J A then costs ~p k per window instead of t p k).

    kind ``dense``: J = a [B, t, n]; ``outer``: J[o, r, c] = a[o, r] b[c] (a [B, t, R], b [B, C]),
    a linear layer's weight whose input is shared by every output; ``rowscale``: J[o, r, c] =
    a[o, r] b[r, c] (a [B, t, R], b [B, R, C])."""

    kind: str
    a: torch.Tensor
    b: torch.Tensor | None = None

    def dense(self) -> torch.Tensor:
        bsz, t = self.a.shape[:2]
        if self.kind == "dense":
            return self.a.reshape(bsz, t, -1)
        if self.kind == "outer":
            return (self.a.unsqueeze(-1) * self.b[:, None, None, :]).reshape(bsz, t, -1)
        return (self.a.unsqueeze(-1) * self.b[:, None]).reshape(bsz, t, -1)


def jacobian(model: ReducedModel, batch: Batch) -> torch.Tensor:
    """J [B, t, p] per sample (analytic factors if the model has them, else vmap of jacrev)."""
    fast = getattr(model, "factors", None)
    if fast is not None:
        f = fast(*batch)
        return torch.cat([f[n].dense() for n in ParamTable.of(model.params).names], -1)
    table = ParamTable.of(model.params)

    def single(params: dict[str, torch.Tensor], *xs: torch.Tensor) -> torch.Tensor:
        return model.forward(params, *(x.unsqueeze(0) for x in xs))[0]

    with sdpa_kernel(SDPBackend.MATH):
        jac = vmap(jacrev(single), in_dims=(None,) + (0,) * len(batch))(model.params, *batch)
    return table.flatten(jac, lead=2)


def ggn_vp(model: ReducedModel, batches: Iterable[Batch], v: torch.Tensor) -> torch.Tensor:
    """G v = sum_i J_i^T J_i v over the data (H = I: the paper scores regression means)."""
    table = ParamTable.of(model.params)
    tangent = table.unflatten(v.to(next(iter(model.params.values())).dtype))
    out = torch.zeros(table.size, dtype=torch.float64)
    with sdpa_kernel(SDPBackend.MATH):
        for batch in batches:
            def f(params: dict[str, torch.Tensor], b: Batch = batch) -> torch.Tensor:
                return model.forward(params, *b)

            _, jv = jvp(f, (model.params,), (tangent,))
            _, pull = vjp(f, model.params)
            (g,) = pull(jv)
            out += table.flatten(g).detach().to(torch.float64)
    return out


# --------------------------------------------------------------------------- sketches
class Sketch(Protocol):
    p: int
    s: int

    def apply(self, x: np.ndarray) -> np.ndarray: ...  # [..., p] -> [..., s]

    def adjoint(self, y: np.ndarray) -> np.ndarray: ...  # [..., s] -> [..., p]


@dataclass
class Srft:
    """S v = sqrt(N/s) DCT_ortho(D [v; 0])[idx]: Rademacher D, N = next_fast_len(p), idx with replacement.

    Stored as seed + indices + signs (p + s numbers), never as a matrix."""

    p: int
    s: int
    seed: int
    n: int = 0
    signs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    idx: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        if self.n == 0:
            self.n = int(sfft.next_fast_len(self.p, real=True))
        if self.signs.size == 0:
            rng = np.random.default_rng(self.seed)
            self.signs = rng.choice(np.array([-1.0, 1.0]), self.p)
            self.idx = np.sort(rng.integers(0, self.n, self.s))
        self.scale = math.sqrt(self.n / self.s)

    def apply(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        padded = np.zeros(x.shape[:-1] + (self.n,), dtype=np.float64 if x.dtype == np.float64 else np.float32)
        padded[..., : self.p] = x * self.signs.astype(padded.dtype)
        return self.scale * sfft.dct(padded, type=2, norm="ortho", axis=-1, workers=1)[..., self.idx]

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        full = np.zeros(y.shape[:-1] + (self.n,))
        flat = full.reshape(-1, self.n)
        yf = y.reshape(-1, self.s)
        for row in range(flat.shape[0]):
            np.add.at(flat[row], self.idx, yf[row])
        back = sfft.idct(full, type=2, norm="ortho", axis=-1, workers=1)[..., : self.p]
        return self.scale * back * self.signs


@dataclass
class IdentitySketch:
    """S = I (s = p): the unsketched dense low-rank score, the oracle of the sketched one."""

    p: int

    @property
    def s(self) -> int:
        return self.p

    def apply(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)

    def adjoint(self, y: np.ndarray) -> np.ndarray:
        return np.asarray(y, dtype=np.float64)


# --------------------------------------------------------------------------- Lanczos
@dataclass
class LanczosResult:
    alpha: np.ndarray  # [k]
    beta: np.ndarray  # [k] (beta[i] couples v_i and v_{i+1})
    sketched: np.ndarray  # [k, s] S v_i
    seconds: float


def sketched_lanczos(matvec: Callable[[np.ndarray], np.ndarray], p: int, k: int, sketch: Sketch,
                     seed: int, progress: bool = True, desc: str = "SLU Lanczos") -> LanczosResult:
    """k steps of plain three-term Lanczos (no re-orthogonalisation) keeping 3 p-vectors + S v_i."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    v = rng.standard_normal(p)
    v /= np.linalg.norm(v)
    v_prev = np.zeros(p)
    beta_prev = 0.0
    alpha = np.zeros(k)
    beta = np.zeros(k)
    sk = np.zeros((k, sketch.s))
    for i in tqdm(range(k), desc=desc, disable=not progress, leave=False):
        sk[i] = sketch.apply(v)
        w = matvec(v)
        alpha[i] = float(w @ v)
        w = w - alpha[i] * v - beta_prev * v_prev
        beta[i] = float(np.linalg.norm(w))
        if beta[i] <= 1e-10 * max(1.0, abs(alpha[0])):  # invariant subspace: stop early
            alpha, beta, sk = alpha[: i + 1], beta[: i + 1], sk[: i + 1]
            break
        v_prev, v, beta_prev = v, w / beta[i], beta[i]
    return LanczosResult(alpha, beta, sk, time.perf_counter() - t0)


def sketched_basis(res: LanczosResult, keep_frac: float = 0.9, kept: int | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Ritz pairs of T, then SVD of (S V W) diag(λ) keeping the top ⌊keep_frac k⌋ left vectors.

    The SVD merges the duplicated ("ghost") Ritz pairs of un-reorthogonalised Lanczos and drops the
    noisy tail (``kept``, if given, is k' itself). Returns U_S [s, k'] (orthonormal) and the singular values [k']."""
    k = res.alpha.shape[0]
    if k == 1:
        lam, w = res.alpha.copy(), np.ones((1, 1))
    else:
        lam, w = eigh_tridiagonal(res.alpha, res.beta[: k - 1])
    ritz = res.sketched.T @ w  # [s, k]
    u, sv, _ = np.linalg.svd(ritz * np.abs(lam)[None, :], full_matrices=False)
    keep = min(kept, k) if kept else max(1, int(math.floor(keep_frac * k)))
    return u[:, :keep], sv[:keep]


# --------------------------------------------------------------------------- basis artefact
@dataclass
class SluBasis:
    """U_S plus everything needed to rebuild S; ``hyper`` records how it was built."""

    u_s: np.ndarray  # [s, k'] float64 (orthonormal columns)
    sketch: Sketch
    hyper: dict[str, Any]

    @property
    def p(self) -> int:
        return self.sketch.p

    def folded(self) -> np.ndarray:
        """A = S^T U_S [p, k']: ||J A||^2 = ||U_S^T S J^T||^2 exactly (one adjoint per column)."""
        return self.sketch.adjoint(self.u_s.T).T

    def save(self, path: str | Path) -> None:
        path = Path(path)
        sk = self.sketch
        blob: dict[str, Any] = {"version": ARTEFACT_VERSION, "hyper": self.hyper,
                                "u_s": torch.from_numpy(self.u_s.astype(np.float32))}
        if isinstance(sk, Srft):
            blob["sketch"] = {"kind": "srft", "p": sk.p, "s": sk.s, "seed": sk.seed, "n": sk.n,
                              "signs": torch.from_numpy(sk.signs.astype(np.int8)),
                              "idx": torch.from_numpy(sk.idx.astype(np.int64))}
        else:
            blob["sketch"] = {"kind": "identity", "p": sk.p}
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(blob, path)
        meta = dict(self.hyper, artefact=path.name, sha256=sha256_file(path))
        path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "SluBasis":
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)  # tensors and plain data only
        if blob.get("version") != ARTEFACT_VERSION:
            raise ValueError(f"{path}: SLU artefact version {blob.get('version')} != {ARTEFACT_VERSION}")
        sk = blob["sketch"]
        sketch: Sketch
        if sk["kind"] == "srft":
            sketch = Srft(sk["p"], sk["s"], sk["seed"], sk["n"], sk["signs"].numpy().astype(np.float64),
                          sk["idx"].numpy())
        else:
            sketch = IdentitySketch(sk["p"])
        return cls(blob["u_s"].numpy().astype(np.float64), sketch, blob["hyper"])


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build_basis(model: ReducedModel, batches: Sequence[Batch], *, k: int, s: int | None, seed: int = 0,
                keep_frac: float = 0.9, progress: bool = True, extra: dict[str, Any] | None = None,
                kept: int | None = None) -> SluBasis:
    """Offline: sketched Lanczos on the GGN over ``batches`` (``s=None``: identity sketch, dense); keeps
    ``kept`` Ritz directions if given, else ⌊keep_frac k⌋."""
    table = ParamTable.of(model.params)
    p = table.size
    if k < 1 or k > p:
        raise ValueError(f"k={k} must be in [1, p={p}]")
    sketch: Sketch = IdentitySketch(p) if s is None else Srft(p, s, seed + 1)
    n = sum(int(b[0].shape[0]) for b in batches)
    rss0 = peak_rss_mb()

    def matvec(v: np.ndarray) -> np.ndarray:
        return ggn_vp(model, batches, torch.from_numpy(v)).numpy()

    res = sketched_lanczos(matvec, p, k, sketch, seed, progress=progress, desc=f"SLU {model.name} Lanczos")
    u_s, sv = sketched_basis(res, keep_frac, kept)
    hyper: dict[str, Any] = {
        "model": model.name, "out_dim": model.out_dim, "p": p, "k": int(res.alpha.shape[0]),
        "k_kept": int(u_s.shape[1]), "keep_frac": round(int(u_s.shape[1]) / int(res.alpha.shape[0]), 6),
        "s": int(sketch.s),
        "sketch": "identity" if s is None else "srft", "seed": seed, "n_ggn": n,
        "ggn": "regression (H = I), sum over samples", "param_names": list(table.names),
        "build_seconds": round(res.seconds, 2), "peak_rss_mb_during_build": round(max(peak_rss_mb(), rss0), 1),
        "top_singular_values": [float(x) for x in sv[:5]],
    }
    hyper.update(extra or {})
    log.info("SLU basis %s: p=%d k=%d kept=%d s=%d n=%d in %.1f s", model.name, p, hyper["k"],
             hyper["k_kept"], sketch.s, n, res.seconds)
    return SluBasis(u_s, sketch, hyper)


# --------------------------------------------------------------------------- scoring
@dataclass(frozen=True)
class _FactorGroup:
    """Parameter blocks scored by one product: their kind, names, A laid out for it, rows R per block."""

    kind: str
    names: tuple[str, ...]
    a: torch.Tensor
    rows: int


class SluScorer:
    """Scores inputs against a basis. ``paper`` uses the folded A = S^T U_S (fast, exact)."""

    def __init__(self, model: ReducedModel, basis: SluBasis) -> None:
        table = ParamTable.of(model.params)
        p = table.size
        if p != basis.p:
            raise ValueError(f"basis has p={basis.p}, model {model.name} has p={p}")
        if basis.hyper.get("out_dim", model.out_dim) != model.out_dim:
            raise ValueError(f"basis out_dim {basis.hyper.get('out_dim')} != model {model.out_dim}")
        self.model = model
        self.basis = basis
        dtype = next(iter(model.params.values())).dtype
        self.a = torch.from_numpy(basis.folded()).to(dtype).contiguous()  # [p, k']
        self.table = table
        self._blocks = {n: self.a[o:o + math.prod(sh)].reshape(*sh, -1)
                        for n, sh, o in zip(table.names, table.shapes, table.offsets)}
        self._factored = getattr(model, "factors", None) is not None
        self._groups: list[_FactorGroup] = []
        self._groups_key: tuple[tuple[str, str], ...] | None = None

    def score_factors(self, factors: dict[str, Factor]) -> torch.Tensor:
        """The paper's score [B] from J in factored form: sum_o ||J_o||^2 - ||J_o A||^2.

        Blocks of one kind and shape are scored together (one GEMM per group instead of one per block):
        online, with one window, the per-op dispatch cost is what the 16 small products spend."""
        groups = self._grouping(factors)
        total: torch.Tensor | float = 0.0
        proj: torch.Tensor | float = 0.0
        for grp in groups:
            fs = [factors[n] for n in grp.names]
            a = torch.cat([f.a.reshape(*f.a.shape[:2], -1) for f in fs], -1)  # [B, t, sum R]
            if grp.kind == "dense":
                total = total + a.square().sum(-1)
                proj = proj + a @ grp.a
                continue
            bsz, t = a.shape[:2]
            if grp.kind == "outer":  # J_g A_g = a_g (b_g A_g^cr): one batched GEMM over the group
                bs = torch.stack([f.b for f in fs])  # [G, B, C]
                total = total + (a.square().reshape(bsz, t, len(fs), -1).sum(-1)
                                 * bs.square().sum(-1).transpose(0, 1)[:, None]).sum(-1)
                inner = torch.bmm(bs, grp.a).reshape(len(fs), bsz, grp.rows, -1)  # [G, B, R, m]
                proj = proj + a @ inner.transpose(0, 1).reshape(bsz, len(fs) * grp.rows, -1)
                continue
            bs = torch.cat([f.b for f in fs], 1)  # rowscale: [B, G R, C]
            total = total + (a.square() @ bs.square().sum(-1).unsqueeze(-1)).squeeze(-1)
            proj = proj + a @ torch.bmm(bs.transpose(0, 1), grp.a).transpose(0, 1)
        return (total - proj.square().sum(-1)).sum(-1)  # type: ignore[union-attr]

    def _grouping(self, factors: dict[str, Factor]) -> list[_FactorGroup]:
        """Groups of blocks with one kind and shape, their A slices laid out for one GEMM (cached)."""
        key = tuple((n, factors[n].kind) for n in self.table.names)
        if self._groups_key != key:
            by: dict[tuple[Any, ...], list[str]] = {}
            for n, kind in key:
                shape = tuple(self._blocks[n].shape[:-1]) if kind != "dense" else ()
                by.setdefault((kind, shape), []).append(n)
            groups = []
            for (kind, shape), names in by.items():
                if kind == "dense":
                    a = torch.cat([self._blocks[n].reshape(-1, self.a.shape[1]) for n in names])
                elif kind == "outer":
                    a = torch.stack([self._blocks[n].permute(1, 0, 2).reshape(shape[1], -1)
                                     for n in names])  # [G, C, R m]: b @ A per block is one GEMM
                else:
                    a = torch.cat([self._blocks[n] for n in names])  # [G R, C, m]
                groups.append(_FactorGroup(kind, tuple(names), a.contiguous(), shape[0] if shape else 0))
            self._groups, self._groups_key = groups, key
        return self._groups

    def score_jacobian(self, jac: torch.Tensor, mode: str = "paper") -> torch.Tensor:
        """Scores [B] from J [B, t, p]."""
        if mode == "paper":
            total = jac.square().sum((1, 2))
            proj = (jac @ self.a).square().sum((1, 2))
            return total - proj
        if mode == "residual":
            sj = torch.from_numpy(np.asarray(self.basis.sketch.apply(jac.detach().double().numpy())))
            proj = sj @ torch.from_numpy(self.basis.u_s)
            return (sj.square().sum((1, 2)) - proj.square().sum((1, 2))).to(jac.dtype)
        if mode == "sketch":  # the paper's score through the online SRFT (memory p + s(k+1))
            sj = torch.from_numpy(np.asarray(self.basis.sketch.apply(jac.detach().double().numpy())))
            proj = sj @ torch.from_numpy(self.basis.u_s)
            return (jac.double().square().sum((1, 2)) - proj.square().sum((1, 2))).to(jac.dtype)
        raise ValueError(f"mode {mode!r}: use 'paper', 'sketch' or 'residual'")

    def score_batch(self, batch: Batch, mode: str = "paper") -> torch.Tensor:
        if mode == "paper" and self._factored:
            return self.score_factors(self.model.factors(*batch))  # type: ignore[attr-defined]
        return self.score_jacobian(jacobian(self.model, batch), mode)

    def score(self, *inputs: torch.Tensor, mode: str = "paper", chunk: int = 256) -> np.ndarray:
        """Scores [B] of raw inputs (prepare + Jacobian + score), chunked."""
        b = int(inputs[0].shape[0])
        out = []
        for lo in range(0, b, chunk):
            with torch.no_grad():
                batch = self.model.prepare(*(x[lo:lo + chunk] for x in inputs))
            out.append(self.score_batch(batch, mode).detach().double().numpy())
        return np.concatenate(out) if out else np.zeros(0)
