"""YOLO26-pose backend with per-joint covariance from the RLE head's sigma (notes §2).

Ultralytics' stock ``predict()`` fuses the model, and Pose26's fuse deletes the live branch's sigma
conv (``cv4_sigma`` / ``one2one_cv4_sigma``), so sigma never comes out. Here the head's class is
swapped for a subclass (weights untouched) that keeps that conv through ``fuse`` and, in eval, appends
sigma in letterbox pixels (sigmoid(logit) x the anchor's stride) after the keypoint channels; NMS (or
the NMS-free top-k) then carries it along with its detection row. Mapping back to the original image:
keypoints by ``(x - pad) / gain`` per axis, sigma by ``/ gain`` (padding irrelevant). Covariance
diag(sigma_x^2, sigma_y^2): sigma is the learned scale of the RLE residual model, not a calibrated
std (the uncertainty artefact rescales it). COCO-17 -> our 13 joints, head = nose.

torch and ultralytics are imported lazily (optional extra, requirements-yolo.txt): importing this
module costs nothing; constructing :class:`YoloPoseDetector` needs them.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable


import cv2
import numpy as np

from services.pose2d.detector import Detection2D, ImageDetector

SOURCE = "yolo"
# SLU_2D hook (paper Sec. III-D, for the 2D detector): called with the model, the letterboxed input
# tensor, the kept rows (N, 91) and their anchors (N indices into the head's concatenated anchor list);
# returns N OOD scores (higher = more out of
# distribution) that become Detection2D.ood_score -> Pose3D.ood_score. services/pose2d/slu_2d.py's
# Slu2dScorer is the SLU one; with ``ood_tau`` a score > tau (or NaN) flags the view OOD ("slu_2d").
# With no scorer the score is None (not computed).
OodScorer = Callable[[Any, Any, np.ndarray, np.ndarray], np.ndarray]
OOD_REASON = "slu_2d"
# COCO keypoint index of each of our 13 joints (shared.joints order): nose, shoulders, elbows, wrists,
# hips, knees, ankles.
COCO_TO_OURS = np.array([0, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16])
NUM_COCO = 17
LETTERBOX_STRIDE = 32
PAD_VALUE = 114
log = logging.getLogger(__name__)


class YoloWeightsError(RuntimeError):
    """The checkpoint cannot be used (missing, not YOLO26-pose, or without a sigma head)."""


@dataclass(frozen=True)
class Letterbox:
    """How an image was letterboxed: per-axis gain (new/old size) and left/top padding (px)."""

    gain_x: float
    gain_y: float
    pad_x: float
    pad_y: float
    shape: tuple[int, int]  # (h, w) of the letterboxed image

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        """Letterbox pixels [..., 2] -> original-image pixels."""
        return (xy - np.array([self.pad_x, self.pad_y])) / np.array([self.gain_x, self.gain_y])

    def sigma_to_original(self, sig: np.ndarray) -> np.ndarray:
        return sig / np.array([self.gain_x, self.gain_y])


def letterbox(img: np.ndarray, imgsz: int, stride: int = LETTERBOX_STRIDE) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio so the long side is ``imgsz``, then pad each side to the next
    multiple of ``stride`` (minimum rectangle, centred, grey 114), as ultralytics' predictor does."""
    h0, w0 = img.shape[:2]
    r = min(imgsz / h0, imgsz / w0)
    new_w, new_h = max(int(round(w0 * r)), 1), max(int(round(h0 * r)), 1)
    dw, dh = (imgsz - new_w) % stride / 2.0, (imgsz - new_h) % stride / 2.0
    out = img if (new_w, new_h) == (w0, h0) else cv2.resize(img, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    out = cv2.copyMakeBorder(out, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)
    return out, Letterbox(new_w / w0, new_h / h0, float(left), float(top), out.shape[:2])


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda:0' when CUDA is available, else 'cpu'; anything else as given."""
    import torch

    if device == "auto":
        return "cuda:0" if torch.cuda.is_available() else "cpu"
    return device


def _sigma_head_class(pose26: type) -> type:
    """A Pose26 subclass whose eval forward also returns sigma (letterbox px) after the keypoints."""
    import torch

    from ultralytics.nn.modules.head import Detect, Pose

    class SigmaPose26(pose26):  # type: ignore[misc, valid-type]
        """Pose26 that keeps and runs its sigma conv at inference (same weights, same outputs + 34 channels)."""

        def forward_head(self, x, box_head, cls_head, pose_head, kpts_head, kpts_sigma_head):  # type: ignore[no-untyped-def]
            preds = Detect.forward_head(self, x, box_head, cls_head)
            if pose_head is None:
                return preds
            bs = x[0].shape[0]
            feats = [pose_head[i](x[i]) for i in range(self.nl)]
            preds["kpts"] = torch.cat([kpts_head[i](f).view(bs, self.nk, -1) for i, f in enumerate(feats)], 2)
            if kpts_sigma_head is not None:
                preds["kpts_sigma"] = torch.cat(
                    [kpts_sigma_head[i](f).view(bs, self.nk_sigma, -1) for i, f in enumerate(feats)], 2)
            return preds

        def _inference(self, x):  # type: ignore[no-untyped-def]
            y = Pose._inference(self, x)  # boxes, scores, decoded keypoints; sets anchors/strides
            if "kpts_sigma" not in x:
                raise RuntimeError("sigma head missing at inference")
            return torch.cat([y, x["kpts_sigma"].sigmoid() * self.strides], 1)

        def fuse(self) -> None:
            live = "one2one_cv4_sigma" if self.end2end else "cv4_sigma"
            keep = getattr(self, live, None)
            pose26.fuse(self)
            setattr(self, live, keep)  # the parent drops it as training-only; we need it

    return SigmaPose26


def check_sigma_head(model: Any, nms_free: bool, where: str) -> Any:
    """The model's Pose26 head after checking it can give sigma on the chosen branch (else a clear error)."""
    from ultralytics.nn.modules.head import Pose26

    head = model.model[-1]
    if not isinstance(head, Pose26):
        raise YoloWeightsError(f"{where}: head is {type(head).__name__}, not Pose26 (YOLO26-pose): "
                               "these weights cannot give sigma")
    if list(head.kpt_shape) != [NUM_COCO, 3] or int(head.nc) != 1:
        raise YoloWeightsError(f"{where}: kpt_shape {list(head.kpt_shape)} nc {head.nc}; want COCO [17, 3] and one class")
    branch = "one2one_cv4_sigma" if nms_free else "cv4_sigma"
    if getattr(head, branch, None) is None:
        raise YoloWeightsError(f"{where}: no {branch} in the head (fused or stripped checkpoint): "
                               "these weights cannot give sigma")
    if nms_free and getattr(head, "one2one_cv2", None) is None:
        raise YoloWeightsError(f"{where}: no one-to-one (NMS-free) branch; use nms_free=False")
    return head


def load_pose_model(weights: str | Path | Any) -> tuple[Any, str]:
    """An unfused ultralytics PoseModel from a checkpoint path, a model yaml (random weights: tests and
    benchmarks), a plain release name (downloaded where internet is reachable), or a model object."""
    if not isinstance(weights, (str, Path)):
        return weights, type(weights).__name__
    w = str(weights)
    if not w:
        raise YoloWeightsError("no YOLO26-pose weights given (HRC_POSE2D_WEIGHTS / --weights)")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    if w.endswith((".yaml", ".yml")):
        from ultralytics.nn.tasks import PoseModel

        return PoseModel(w, nc=1, verbose=False), w  # pose checkpoints have one class (person)
    p = Path(w)
    if not p.is_file():
        if p.parent != Path("."):
            raise YoloWeightsError(f"weights file {p} does not exist")
        try:  # a release name such as 'yolo26n-pose.pt': ultralytics fetches it (internet only)
            from ultralytics.utils.downloads import attempt_download_asset

            p = Path(attempt_download_asset(w))
        except Exception as exc:
            raise YoloWeightsError(f"weights {w!r} not found locally and could not be downloaded ({exc}); "
                                   "give a local path") from None
        if not p.is_file():
            raise YoloWeightsError(f"weights {w!r} not found locally and could not be downloaded; give a local path")
    from ultralytics.nn.tasks import load_checkpoint

    model, _ = load_checkpoint(str(p), device="cpu", fuse=False)
    return model, str(p)


class YoloPoseDetector(ImageDetector):
    """Per image: people as :class:`Detection2D` (13 joints, 2x2 covariance from sigma, visibility)."""

    name = "yolo26-pose"
    source = SOURCE

    def __init__(self, weights: str | Path | Any, device: str = "auto", imgsz: int = 640, conf: float = 0.25,
                 iou: float = 0.7, nms_free: bool = False, max_det: int = 20, fuse: bool = True,
                 ood_scorer: OodScorer | None = None, ood_tau: float | None = None,
                 logger: logging.Logger | None = None) -> None:
        import torch

        from ultralytics.nn.modules.head import Pose26

        self.log = logger or log
        self.imgsz, self.conf, self.iou, self.nms_free, self.max_det = imgsz, conf, iou, nms_free, max_det
        model, where = load_pose_model(weights)
        head = check_sigma_head(model, nms_free, where)
        head.__class__ = _sigma_head_class(Pose26)
        model.end2end = nms_free
        self.device = torch.device(resolve_device(device))
        model = model.float().eval()
        if fuse:
            model.fuse(verbose=False)
        model = model.to(self.device)
        if self.device.type == "cpu":  # oneDNN convolutions are faster in NHWC (ultralytics' predictor does the same)
            model = model.to(memory_format=torch.channels_last)
        self.model = model
        self.head = head
        self.set_ood_scorer(ood_scorer, ood_tau)
        self._last_input: Any = None
        self.last_anchors = np.zeros(0, np.int64)  # anchor index of each row of the last raw_rows()
        self.log.info("YOLO26-pose %s on %s: imgsz=%d branch=%s conf=%.2f (sigma kept)", where, self.device, imgsz,
                      "one-to-one (NMS-free)" if nms_free else "one-to-many + NMS", conf)

    def set_ood_scorer(self, scorer: OodScorer | None, tau: float | None = None) -> None:
        """Attach an OOD scorer (after construction, since SLU_2D needs the prepared model) and its
        calibrated threshold (None: scores only, no flag)."""
        self.ood_scorer, self.ood_tau = scorer, tau

    def preprocess(self, image: np.ndarray) -> tuple[Any, Letterbox]:
        """BGR uint8 HxWx3 -> letterboxed RGB float tensor 1x3xhxw in [0, 1]."""
        import torch

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be HxWx3 uint8 BGR, got {image.shape} {image.dtype}")
        lb, info = letterbox(image, self.imgsz)
        t = torch.from_numpy(np.ascontiguousarray(lb[:, :, ::-1].transpose(2, 0, 1))).to(self.device)
        return t.float().div_(255.0).unsqueeze(0), info

    def raw_rows(self, image: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """Kept detections (N, 6 + 51 + 34) in letterbox pixels: box xyxy, score, class, keypoints
        (x, y, visibility) x 17, sigma (x, y) x 17; and the letterbox. Each row's anchor index (which grid
        cell of which level made it; SLU_2D linearises the head there) is left in ``last_anchors``."""
        import torch

        from ultralytics.utils.nms import non_max_suppression

        x, info = self.preprocess(image)
        self._last_input = x
        with torch.inference_mode():
            out = self.model(x)
            y, raw = (out[0], out[1]) if isinstance(out, (tuple, list)) else (out, None)
            kept, keep = non_max_suppression(y, self.conf, self.iou, nc=1, max_det=self.max_det, end2end=self.nms_free,
                                             return_idxs=True)
            idx = keep[0].view(-1).long()
            if self.nms_free and len(idx):  # rows index the head's top-k: map back to anchors (-1: unknown)
                if raw is None:
                    idx = torch.full_like(idx, -1)
                else:
                    p = raw["one2one"] if "one2one" in raw else raw
                    idx = self.head.get_topk_index(p["scores"].sigmoid().permute(0, 2, 1), self.head.max_det)[2][0][idx]
        self.last_anchors = idx.cpu().numpy().astype(np.int64)
        return kept[0].float().cpu().numpy(), info

    def detect_image(self, cam: str, image: np.ndarray) -> list[Detection2D]:
        rows, info = self.raw_rows(image)
        scores = np.full(len(rows), np.nan)
        if self.ood_scorer is not None and len(rows):
            scores = np.asarray(self.ood_scorer(self.model, self._last_input, rows, self.last_anchors),
                                float).reshape(-1)
        out = []
        for r, sc in zip(rows, scores):
            flagged = self.ood_scorer is not None and self.ood_tau is not None and not (sc <= self.ood_tau)  # NaN: OOD
            kp = r[6:6 + 3 * NUM_COCO].reshape(NUM_COCO, 3)
            sig = r[6 + 3 * NUM_COCO:6 + 5 * NUM_COCO].reshape(NUM_COCO, 2)
            xy = info.to_original(kp[:, :2])[COCO_TO_OURS]
            s = info.sigma_to_original(sig)[COCO_TO_OURS]
            cov = np.zeros((len(COCO_TO_OURS), 2, 2))
            cov[:, 0, 0], cov[:, 1, 1] = s[:, 0] ** 2, s[:, 1] ** 2
            box = np.concatenate([info.to_original(r[0:2]), info.to_original(r[2:4])])
            out.append(Detection2D(cam=cam, keypoints=xy.astype(np.float64), cov=cov,
                                   confidence=kp[COCO_TO_OURS, 2].astype(np.float64), box=box.astype(np.float64),
                                   score=float(r[4]), source=SOURCE, ood=bool(flagged),
                                   ood_reason=OOD_REASON if flagged else "",
                                   ood_score=float(sc) if np.isfinite(sc) else None))
        return out
