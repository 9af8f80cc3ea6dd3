"""SLU_2D: sketched Lanczos uncertainty of the YOLO26-pose keypoint head (paper Sec. III-D, 2D detector).

What is linearised (the "pose head only" variant the issue allows for the YOLO backend): for each of
the head's three pyramid levels, on the branch the detector runs (``cv4*`` one-to-many + NMS, or
``one2one_cv4*`` with ``nms_free``),

- the second 3x3 ``Conv`` of the keypoint tower (``cv4[l][1]``: conv weight + bias with its BatchNorm
  folded in, i.e. exactly the parameters ``fuse()`` leaves), and
- the rows of the final 1x1 keypoint conv (``cv4_kpts[l]``) that produce the reduced outputs (the
  other 45 rows have a zero Jacobian for them, so leaving them out changes no score).

For yolo26n-pose (c4 = 85) that is p = 3 x (85*85*9 + 85 + 6*85 + 6) = 196,878 parameters. The
backbone, neck, box/class/sigma branches and the first keypoint Conv stay frozen and run in
``prepare`` without gradients (the sigma conv does not touch the means, cf. the RLE note in
yolo_detector.py).

Reduced outputs (t = 6): the decoded (x, y) of COCO nose, left wrist and right wrist of one detection,
i.e. at that detection's anchor, in units of the anchor's grid cell (letterbox px / stride, the head's
own regression units). Why not pixels: the levels' parameters are disjoint, so G is block-diagonal by
level, and in pixels the stride-32 block's eigenvalues are 16x those of the stride-8 one: the top-k
basis would be spent on the coarsest level alone. A 3x3 conv at one output cell only sees the 3x3
neighbourhood of its input, so the batch carries that zero-padded patch of the first Conv's output,
the anchor's level (one-hot) and grid point: the tail is then a few small matmuls per sample.

Offline: ``python -m services.pose2d.slu_2d build --weights W --images DIR_OR_GLOB --out models/slu_2d.pt``
builds the basis (shared/slu.py) on the top-scoring anchor of a subsample of images, then
sets tau as the conformal (1 - eps_OOD) quantile (shared/ood_threshold.py) of the scores of
disjoint held-out images (``<stem>_tau.json``). Online: :class:`Slu2dScorer` is the detector's
``OodScorer`` hook; it reuses the backbone features of the detector's own forward pass.
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_weights
from tqdm import tqdm

from shared.artefacts import basis_tau_path
from shared.ood_threshold import OodThreshold, calibrate_threshold
from shared.slu import Batch, ParamTable, SluBasis, SluScorer, build_basis, sha256_file

log = logging.getLogger(__name__)

# COCO keypoint indices of the reduced outputs (the paper's pose OOD slice: nose = our head, wrists).
REDUCED_KPTS: tuple[int, ...] = (0, 9, 10)
REDUCED_OUTPUTS: tuple[str, ...] = ("nose_x", "nose_y", "l_wrist_x", "l_wrist_y", "r_wrist_x", "r_wrist_y")
MODEL_NAME = "yolo26_pose_head"
EPS_OOD = 0.05
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
FINGERPRINT_RTOL = 1e-4


def _live_branch(head: nn.Module) -> tuple[nn.ModuleList, nn.ModuleList, str]:
    """(keypoint towers, 1x1 keypoint convs, prefix) of the branch the detector runs."""
    if head.end2end:
        return head.one2one_cv4, head.one2one_cv4_kpts, "one2one_"
    return head.cv4, head.cv4_kpts, ""


def _folded_conv(block: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of an ultralytics ``Conv`` with BatchNorm folded in (as ``fuse()`` would give);
    why: the basis must describe the same parameters for a fused (service) and an unfused model."""
    conv = block.conv
    if not hasattr(block, "bn"):  # already fused
        bias = conv.bias if conv.bias is not None else torch.zeros(conv.out_channels)
        return conv.weight.detach(), bias.detach()
    bn = block.bn
    w, b = fuse_conv_bn_weights(conv.weight, conv.bias, bn.running_mean, bn.running_var, bn.eps, bn.weight, bn.bias)
    return w.detach(), b.detach()


class YoloPoseReduced:
    """:class:`shared.slu.ReducedModel` of a YOLO26-pose model (see the module docstring).

    ``prepare(x, anchors)``: letterboxed input [B, 3, h, w] (or [1, ...] with several anchors of that
    image) and anchor indices [B] into the head's concatenated anchor list (None: each image's
    top-scoring anchor). Batch: (patch [B, c4, 3, 3], level one-hot [B, L], grid point [B, 2]).
    Output [B, 6] in :data:`REDUCED_OUTPUTS` order, grid-cell units (x stride = letterbox px).
    """

    name = MODEL_NAME

    def __init__(self, model: nn.Module, kpts: Sequence[int] = REDUCED_KPTS) -> None:
        self.model = model
        self.head = model.model[-1]
        towers, kpt_convs, prefix = _live_branch(self.head)
        self.towers = towers
        self.branch = "one-to-one (NMS-free)" if prefix else "one-to-many"
        ndim = int(self.head.kpt_shape[1])
        self.kpts = tuple(int(k) for k in kpts)
        self.out_dim = 2 * len(self.kpts)
        rows = [ndim * k + c for k in self.kpts for c in (0, 1)]
        self.nl = int(self.head.nl)
        self.acts = [towers[lvl][1].act for lvl in range(self.nl)]
        params: dict[str, torch.Tensor] = {}
        names: dict[str, str] = {}
        for lvl in range(self.nl):
            w, b = _folded_conv(towers[lvl][1])
            params[f"l{lvl}.conv.weight"], params[f"l{lvl}.conv.bias"] = w.float().cpu(), b.float().cpu()
            kc = kpt_convs[lvl]
            params[f"l{lvl}.kpt.weight"] = kc.weight.detach()[rows, :, 0, 0].float().cpu()
            params[f"l{lvl}.kpt.bias"] = kc.bias.detach()[rows].float().cpu()
            names[f"l{lvl}.conv"] = f"{prefix}cv4.{lvl}.1 (BN folded)"
            names[f"l{lvl}.kpt"] = f"{prefix}cv4_kpts.{lvl} rows {rows}"
        self.params = {k: v.contiguous() for k, v in params.items()}
        self.source_names = names
        self.device = next(model.parameters()).device

    # ------------------------------------------------------------------ frozen part
    def fingerprint(self) -> list[float]:
        """(L2 norm, sum) of the linearised parameter vector: ties a basis to these weights."""
        v = ParamTable.of(self.params).flatten(self.params).double()
        return [float(v.norm()), float(v.sum())]

    def head_inputs(self, x: torch.Tensor) -> tuple[list[torch.Tensor], Any]:
        """The neck's feature maps the head sees, and the model's raw prediction dict, for input x."""
        feats: list[list[torch.Tensor]] = []
        hook = self.head.register_forward_pre_hook(lambda _m, args: feats.append(list(args[0])))
        try:
            with torch.no_grad():
                out = self.model(x.to(self.device))
        finally:
            hook.remove()
        return feats[0], out[1] if isinstance(out, (tuple, list)) else None

    def top_anchors(self, raw: Any) -> torch.Tensor:
        """Each image's highest-scoring anchor on the live branch (unlabelled images: the basis data)."""
        if raw is None:
            raise RuntimeError("model returned no raw prediction dict (export mode?)")
        p = raw[("one2one" if self.head.end2end else "one2many")] if "one2one" in raw else raw
        return p["scores"].amax(1).argmax(-1)

    def prepare(self, x: torch.Tensor, anchors: torch.Tensor | None = None,
                feats: list[torch.Tensor] | None = None) -> Batch:
        with torch.no_grad():
            raw = None
            if feats is None:
                feats, raw = self.head_inputs(x)
            if anchors is None:
                anchors = self.top_anchors(raw if raw is not None else self.head_inputs(x)[1])
            from ultralytics.utils.tal import make_anchors

            points, _ = make_anchors(feats, self.head.stride, 0.5)  # [A, 2] grid units
            sizes = [int(f.shape[2] * f.shape[3]) for f in feats]
            anchors = torch.as_tensor(anchors, dtype=torch.long).reshape(-1).cpu()
            bsz = int(feats[0].shape[0])
            img = torch.zeros_like(anchors) if bsz == 1 else torch.arange(bsz)
            if bsz != 1 and len(anchors) != bsz:
                raise ValueError(f"{len(anchors)} anchors for {bsz} images")
            if len(anchors) and (anchors.min() < 0 or anchors.max() >= sum(sizes)):
                raise ValueError(f"anchor index out of range [0, {sum(sizes)})")
            offsets = np.cumsum([0] + sizes)
            level = torch.as_tensor(np.searchsorted(offsets, anchors.numpy(), side="right") - 1)
            c4 = self.params["l0.conv.weight"].shape[1]
            patch = torch.zeros(len(anchors), c4, 3, 3)
            for lvl in range(self.nl):
                sel = (level == lvl).nonzero().view(-1)
                if not len(sel):
                    continue
                fmap = F.pad(self.towers[lvl][0](feats[lvl].to(self.device)), (1, 1, 1, 1))  # conv padding = 1
                w = int(feats[lvl].shape[3])
                pos = anchors[sel] - int(offsets[lvl])
                for j, r, c, b in zip(sel.tolist(), (pos // w).tolist(), (pos % w).tolist(), img[sel].tolist()):
                    patch[j] = fmap[b, :, r:r + 3, c:c + 3].float().cpu()
            onehot = F.one_hot(level, self.nl).float()
            return patch.clone(), onehot, points[anchors].float().cpu().clone()

    # ------------------------------------------------------------------ linearised tail
    def forward(self, params: dict[str, torch.Tensor], patch: torch.Tensor, onehot: torch.Tensor,
                point: torch.Tensor) -> torch.Tensor:
        raws = []
        for lvl in range(self.nl):  # every level on every sample, masked: one batch, no data-dependent branches
            w = params[f"l{lvl}.conv.weight"]  # a 3x3 conv at one cell of its 3x3 patch is one matmul (forward AD
            # through conv2d on CPU is ~50x slower than through this)
            h = self.acts[lvl](patch.flatten(1) @ w.reshape(w.shape[0], -1).T + params[f"l{lvl}.conv.bias"])
            raws.append(h.flatten(1) @ params[f"l{lvl}.kpt.weight"].T + params[f"l{lvl}.kpt.bias"])
        raw = (torch.stack(raws, 1) * onehot[..., None]).sum(1)
        xy = raw.reshape(raw.shape[0], -1, 2) + point[:, None, :]  # Pose26.kpts_decode without the stride
        return xy.reshape(raw.shape[0], self.out_dim)


class Slu2dScorer:
    """The detector's ``OodScorer``: SLU_2D (paper formula) of every kept detection, by its anchor.

    It hooks the head's input so the detector's own forward pass provides the features (no second
    backbone run); ``tau`` is the calibrated threshold (score > tau: that view is OOD)."""

    def __init__(self, model: nn.Module, basis: SluBasis, tau: OodThreshold | None = None) -> None:
        self.reduced = YoloPoseReduced(model)
        want = basis.hyper.get("param_fingerprint")
        have = self.reduced.fingerprint()
        if want is not None and not np.allclose(have, want, rtol=FINGERPRINT_RTOL, atol=1e-6):
            raise ValueError(f"SLU_2D basis was built for other pose-head weights (fingerprint {want} != {have}); "
                             "rebuild it for these weights")
        self.slu = SluScorer(self.reduced, basis)
        self.tau = tau
        self._seen: tuple[Any, list[torch.Tensor]] | None = None
        self._x_hook = model.register_forward_pre_hook(self._remember_input)
        self._f_hook = self.reduced.head.register_forward_pre_hook(self._remember_feats)
        self._last_x: Any = None

    def _remember_input(self, _m: nn.Module, args: tuple[Any, ...]) -> None:
        self._last_x = args[0] if args else None

    def _remember_feats(self, _m: nn.Module, args: tuple[Any, ...]) -> None:
        self._seen = (self._last_x, list(args[0]))

    def close(self) -> None:
        self._x_hook.remove()
        self._f_hook.remove()

    def score_anchors(self, x: torch.Tensor, anchors: np.ndarray | torch.Tensor | None) -> np.ndarray:
        """Scores [N] of the given anchors of image x (None: its top-scoring anchor).

        The paper's score is clipped at 0: the true residual ||J (I - P)||^2 is >= 0, a negative value is
        sketch noise on a well-explained input, and the clip is monotone (a tau >= 0 decides the same)."""
        feats = self._seen[1] if self._seen is not None and self._seen[0] is x and anchors is not None else None
        batch = self.reduced.prepare(x, None if anchors is None else torch.as_tensor(anchors), feats=feats)
        return np.maximum(self.slu.score_batch(batch).detach().double().numpy(), 0.0)

    def __call__(self, model: Any, x: Any, rows: np.ndarray, anchors: np.ndarray) -> np.ndarray:
        if model is not self.reduced.model:
            raise ValueError("Slu2dScorer was built for another model object than the detector's")
        if len(anchors) != len(rows):
            raise ValueError(f"{len(anchors)} anchors for {len(rows)} rows")
        return self.score_anchors(x, anchors)

    @classmethod
    def load(cls, model: nn.Module, basis_path: str | os.PathLike[str], *, imgsz: int | None = None,
             nms_free: bool | None = None, weights: str | os.PathLike[str] | None = None,
             require_tau: bool = True) -> "Slu2dScorer":
        """Basis + its calibrated tau, checked against the weights, the branch and imgsz (a basis or tau
        made for another configuration would gate on meaningless numbers)."""
        bp = Path(basis_path)
        basis = SluBasis.load(bp)
        h = basis.hyper
        if h.get("model") != MODEL_NAME:
            raise ValueError(f"{bp}: not an SLU_2D basis (model {h.get('model')!r})")
        want_sha = h.get("weights_sha256")
        if want_sha and weights is not None and Path(weights).is_file() and sha256_file(weights) != want_sha:
            raise ValueError(f"SLU_2D basis {bp} was built for other weights than {weights}; rebuild it")
        if imgsz is not None and h.get("imgsz") not in (None, imgsz):
            raise ValueError(f"SLU_2D basis {bp} was built at imgsz={h.get('imgsz')}, the detector runs {imgsz}")
        if nms_free is not None and h.get("nms_free") not in (None, nms_free):
            raise ValueError(f"SLU_2D basis {bp} was built with nms_free={h.get('nms_free')}, the detector uses {nms_free}")
        tp = basis_tau_path(bp)
        tau = None
        if tp.is_file():
            tau = OodThreshold.load(tp)
            if not tau.scorer_id.endswith(sha256_file(bp)[:16]):
                raise ValueError(f"{tp} was calibrated for another basis than {bp} ({tau.scorer_id})")
        elif require_tau:
            raise FileNotFoundError(f"no calibrated tau {tp} next to the SLU_2D basis (tau is never hand-set: "
                                    "python -m services.pose2d.slu_2d build writes both)")
        scorer = cls(model, basis, tau)
        log.info("SLU_2D: basis %s (p=%d, k'=%d, s=%d, %s), tau=%s", bp.name, basis.p, basis.u_s.shape[1],
                 basis.sketch.s, scorer.reduced.branch, f"{tau.tau:.6g} ({tau.calibration})" if tau else "none")
        return scorer


# --------------------------------------------------------------------------- offline build
def list_images(spec: str) -> list[Path]:
    """A directory's images (sorted) or a glob's matches (sorted)."""
    p = Path(spec)
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTS) if p.is_dir() else \
        sorted(Path(f) for f in glob.glob(spec, recursive=True))
    if not files:
        raise FileNotFoundError(f"no images in {spec!r}")
    return files


def split_images(files: Sequence[Path], n_ggn: int, n_cal: int, seed: int) -> tuple[list[Path], list[Path]]:
    """Disjoint seeded subsamples: GGN (basis) images and held-out calibration images."""
    perm = np.random.default_rng(seed).permutation(len(files))
    ggn = sorted(files[i] for i in perm[:n_ggn])
    cal = sorted(files[i] for i in perm[n_ggn:n_ggn + n_cal])
    if not ggn or not cal:
        raise ValueError(f"{len(files)} images cannot give {n_ggn} GGN + {n_cal} calibration images")
    if len(cal) < n_cal:
        log.warning("only %d calibration images (asked %d): %d images in all", len(cal), n_cal, len(files))
    return ggn, cal


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    return img


def _files_sha(files: Sequence[Path]) -> str:
    return hashlib.sha256("\n".join(f.name for f in files).encode()).hexdigest()[:16]


def ggn_batches(detector: Any, reduced: YoloPoseReduced, files: Sequence[Path], batch: int = 32,
                progress: bool = True) -> list[Batch]:
    """The top-scoring anchor of each image, prepared, grouped into batches (built once, reused by every
    Lanczos step)."""
    rows: list[Batch] = []
    for f in tqdm(files, desc="SLU_2D GGN images", disable=not progress, leave=False):
        rows.append(reduced.prepare(detector.preprocess(_read(f))[0], None))
    return [tuple(torch.cat([r[i] for r in rows[lo:lo + batch]]) for i in range(len(rows[0])))
            for lo in range(0, len(rows), batch)]


def image_scores(detector: Any, scorer: Slu2dScorer, files: Sequence[Path], progress: bool = True) -> np.ndarray:
    """SLU_2D of each image's top-scoring anchor."""
    out = [scorer.score_anchors(detector.preprocess(_read(f))[0], None)[0]
           for f in tqdm(files, desc="SLU_2D calibration", disable=not progress, leave=False)]
    return np.asarray(out, dtype=np.float64)


def build(weights: str, images: str, out: Path, *, k: int = 100, s: int | None = 20000, n_ggn: int = 500,
          n_cal: int = 500, eps_ood: float = EPS_OOD, imgsz: int = 640, nms_free: bool = False, seed: int = 0,
          device: str = "cpu", description: str = "", progress: bool = True) -> tuple[SluBasis, OodThreshold]:
    """Basis on n_ggn images, tau on n_cal disjoint held-out images; writes ``out`` (+ .json) and
    ``<stem>_tau.json``."""
    from services.pose2d.yolo_detector import YoloPoseDetector

    t0 = time.perf_counter()
    files = list_images(images)
    ggn_files, cal_files = split_images(files, n_ggn, n_cal, seed)
    det = YoloPoseDetector(weights, device=device, imgsz=imgsz, nms_free=nms_free)
    reduced = YoloPoseReduced(det.model)
    wpath = Path(weights) if isinstance(weights, (str, Path)) else None
    data = {"images": str(images), "n_images": len(files), "description": description,
            "ggn_images": len(ggn_files), "ggn_files_sha": _files_sha(ggn_files),
            "cal_images": len(cal_files), "cal_files_sha": _files_sha(cal_files), "split_seed": seed,
            "anchor": "top-scoring anchor of the live branch per image"}
    extra: dict[str, Any] = {
        "weights": str(weights), "weights_sha256": sha256_file(wpath) if wpath and wpath.is_file() else None,
        "imgsz": imgsz, "nms_free": nms_free, "branch": reduced.branch, "reduced_outputs": list(REDUCED_OUTPUTS),
        "reduced_coco_kpts": list(REDUCED_KPTS), "linearised": reduced.source_names,
        "param_fingerprint": reduced.fingerprint(), "units": "grid cells (letterbox px / stride)", "data": data,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    log.info("SLU_2D build: %d images (%d GGN, %d calibration), p=%d, k=%d, s=%s, %s branch, imgsz=%d",
             len(files), len(ggn_files), len(cal_files), ParamTable.of(reduced.params).size, k, s, reduced.branch, imgsz)
    batches = ggn_batches(det, reduced, ggn_files, progress=progress)
    basis = build_basis(reduced, batches, k=k, s=s, seed=seed, progress=progress, extra=extra)
    basis.save(out)
    scorer = Slu2dScorer(det.model, basis)
    scores = image_scores(det, scorer, cal_files, progress=progress)
    thr = calibrate_threshold(scores, eps_ood, scorer_id=f"{out.name}:{sha256_file(out)[:16]}",
                              calibration=f"{len(scores)} held-out images of {images} disjoint from the GGN set "
                                          f"(seed {seed}), top-scoring anchor each" + (f"; {description}" if description else ""))
    tp = basis_tau_path(out)
    blob = dict(thr.model_dump(), hyper={key: basis.hyper[key] for key in
                                         ("k", "k_kept", "s", "sketch", "seed", "p", "n_ggn", "imgsz", "nms_free")},
                weights=str(weights), weights_sha256=extra["weights_sha256"], data=data)
    tp.write_text(json.dumps(blob, indent=2) + "\n")
    if not np.isfinite(thr.tau):
        log.warning("tau is +inf: %d calibration scores are too few for eps_OOD=%.3g", len(scores), eps_ood)
    log.info("SLU_2D: tau=%.6g (eps_OOD=%.3g, n_cal=%d, rank %d) -> %s, %s in %.1f s", thr.tau, eps_ood, thr.n_cal,
             thr.rank, out, tp.name, time.perf_counter() - t0)
    scorer.close()
    return basis, thr


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["build"])
    ap.add_argument("--weights", required=True, help="YOLO26-pose checkpoint (or a model yaml: random weights)")
    ap.add_argument("--images", required=True, help="in-distribution images: a directory or a glob")
    ap.add_argument("--out", type=Path, default=Path("models/slu_2d.pt"))
    ap.add_argument("--k", type=int, default=100, help="Lanczos iterations")
    ap.add_argument("--s", type=int, default=20000, help="sketch size (0: identity sketch, dense)")
    ap.add_argument("--n-ggn", type=int, default=500, help="images for the GGN (basis)")
    ap.add_argument("--n-cal", type=int, default=500, help="held-out images for tau")
    ap.add_argument("--eps-ood", type=float, default=EPS_OOD, help="tau = conformal (1 - eps) quantile")
    ap.add_argument("--imgsz", type=int, default=640)
    ap.add_argument("--nms-free", action="store_true", help="linearise the one-to-one branch")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--description", default="", help="what the images are (recorded in the artefacts)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(int(os.environ.get("HRC_TORCH_THREADS", "1")))
    build(args.weights, args.images, args.out, k=args.k, s=args.s or None, n_ggn=args.n_ggn, n_cal=args.n_cal,
          eps_ood=args.eps_ood, imgsz=args.imgsz, nms_free=args.nms_free, seed=args.seed, device=args.device,
          description=args.description, progress=not args.no_progress)


if __name__ == "__main__":
    main()
