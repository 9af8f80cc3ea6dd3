"""YOLO26-pose backend: the sigma it returns is the head's own training-mode sigma mapped to pixels.

Needs the optional extra (torch + torchvision + ultralytics, requirements-yolo.txt; run with
``.venv-yolo/bin/python -m pytest tests/pose2d/test_yolo_sigma.py``); skipped otherwise. Offline: a
random-weight model built from ultralytics' bundled ``yolo26n-pose.yaml`` (its last 1x1 convs
re-drawn so every anchor differs), small images (the CPU is shared).
"""
from __future__ import annotations

import copy

import numpy as np
import pytest

from tests.pose2d.yolo_env import require_ultralytics

require_ultralytics("YOLO backend tests")
import torch  # noqa: E402
from ultralytics.nn.tasks import PoseModel  # noqa: E402

from services.pose2d.yolo_detector import (  # noqa: E402
    COCO_TO_OURS,
    YoloPoseDetector,
    YoloWeightsError,
    letterbox,
)

IMGSZ = 160


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = PoseModel("yolo26n-pose.yaml", nc=1, verbose=False).eval()
    head = m.model[-1]
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # random final convs: scores, keypoints and sigma differ from anchor to anchor
        for name in ("cv4_kpts", "cv4_sigma", "one2one_cv4_kpts", "one2one_cv4_sigma", "cv3", "one2one_cv3"):
            for seq in getattr(head, name):
                conv = seq if isinstance(seq, torch.nn.Conv2d) else seq[-1]
                conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * 0.3)
                conv.bias.copy_(torch.randn(conv.bias.shape, generator=g))
    return m


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:150, 0:200]
    img = np.stack([(x * 1.2) % 255, (y * 1.7) % 255, (x + y) % 255], axis=-1) + rng.normal(0, 20, (150, 200, 3))
    return np.clip(img, 0, 255).astype(np.uint8)  # 200x150: letterbox gain 0.8, padding in y


def _reference(m, x, nms_free):
    """Training-mode sigma and decoded keypoints of the unfused head at every anchor, letterbox px."""
    from ultralytics.utils.tal import make_anchors

    head = m.model[-1]
    feats = []
    hook = head.register_forward_pre_hook(lambda mod, args: feats.append([f.clone() for f in args[0]]))
    with torch.no_grad():
        m(x)
    hook.remove()
    head.training = True  # the head's own flag only: Pose26.forward_head then returns kpts_sigma (BN stays eval)
    try:
        with torch.no_grad():
            p = head.forward_head(feats[0], **(head.one2one if nms_free else head.one2many))
    finally:
        head.training = False
    anchors, strides = make_anchors(feats[0], head.stride, 0.5)
    s = strides[:, 0]
    sigma = (p["kpts_sigma"][0].sigmoid() * s).numpy().reshape(17, 2, -1)  # [17, 2, A]
    k = p["kpts"][0].numpy().reshape(17, 3, -1)
    kx = (k[:, 0] + anchors[:, 0].numpy()) * s.numpy()
    ky = (k[:, 1] + anchors[:, 1].numpy()) * s.numpy()
    return sigma, np.stack([kx, ky], axis=1)  # [17, 2, A] each


@pytest.mark.parametrize("nms_free", [False, True], ids=["nms", "nms_free"])
def test_sigma_equals_training_mode_sigma_mapped_to_pixels(model, image, nms_free):
    det = YoloPoseDetector(copy.deepcopy(model), device="cpu", imgsz=IMGSZ, conf=0.0, nms_free=nms_free, max_det=8)
    x, info = det.preprocess(image)
    sigma_ref, kpts_ref = _reference(copy.deepcopy(model), x, nms_free)
    rows, info2 = det.raw_rows(image)
    assert info2 == info and abs(info.gain_x - 0.8) < 1e-9 and info.pad_y > 0
    assert rows.shape == (8, 6 + 51 + 34)
    dets = det.detect_image("cam0", image)
    assert len(dets) == len(rows)
    for r, d in zip(rows, dets):
        kp = r[6:57].reshape(17, 3)[:, :2]
        err = np.abs(kpts_ref - kp[:, :, None]).max(axis=(0, 1))  # per anchor
        a = int(np.argmin(err))
        assert err[a] < 1e-3 * IMGSZ, err[a]  # this row is anchor a (fused vs unfused: float noise only)
        assert np.sort(err)[1] > 1.0  # and no other anchor is close: the match is unambiguous
        sig = r[57:91].reshape(17, 2)
        np.testing.assert_allclose(sig, sigma_ref[:, :, a], rtol=1e-4, atol=1e-5)
        gain = np.array([info.gain_x, info.gain_y])
        np.testing.assert_allclose(np.sqrt(np.diagonal(d.cov, axis1=1, axis2=2)), (sigma_ref[:, :, a] / gain)[COCO_TO_OURS],
                                   rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(d.keypoints, ((kp - [info.pad_x, info.pad_y]) / gain)[COCO_TO_OURS], atol=1e-3)
        assert d.source == "yolo" and d.cov.shape == (13, 2, 2) and np.all(d.cov[:, 0, 1] == 0)
    # sigma is bounded by one grid cell of the coarsest level (32 px) in letterbox pixels
    assert (rows[:, 57:91] > 0).all() and (rows[:, 57:91] < 32).all()


def test_letterbox_matches_ultralytics(image):
    from ultralytics.data.augment import LetterBox

    ours, info = letterbox(image, IMGSZ)
    theirs = LetterBox((IMGSZ, IMGSZ), auto=True, stride=32)(image=image)
    assert ours.shape == theirs.shape == (128, 160, 3)
    assert np.abs(ours.astype(int) - theirs.astype(int)).max() <= 1


def test_weights_without_sigma_are_refused(model):
    m = copy.deepcopy(model)
    m.model[-1].cv4_sigma = None
    with pytest.raises(YoloWeightsError, match="cannot give sigma"):
        YoloPoseDetector(m, device="cpu", imgsz=IMGSZ, nms_free=False)
    m2 = copy.deepcopy(model)
    m2.model[-1].one2one_cv4_sigma = None
    with pytest.raises(YoloWeightsError, match="cannot give sigma"):
        YoloPoseDetector(m2, device="cpu", imgsz=IMGSZ, nms_free=True)
    with pytest.raises(YoloWeightsError, match="does not exist"):
        YoloPoseDetector("/nonexistent/yolo26n-pose.pt", device="cpu")


def test_detect_model_is_refused():
    from ultralytics.nn.tasks import DetectionModel

    with pytest.raises(YoloWeightsError, match="not Pose26"):
        YoloPoseDetector(DetectionModel("yolo26n.yaml", verbose=False), device="cpu", imgsz=IMGSZ)


def test_ood_scorer_hook_reaches_the_detections(model, image):
    """SLU_2D plugs in here: the scorer sees the model, the letterboxed input, the kept rows and anchors."""
    seen = {}

    def scorer(m, x, rows, anchors):
        seen["shape"] = tuple(x.shape)
        return np.arange(len(rows), dtype=float) / 10.0

    det = YoloPoseDetector(copy.deepcopy(model), device="cpu", imgsz=IMGSZ, conf=0.0, max_det=3, ood_scorer=scorer)
    dets = det.detect_image("cam0", image)
    assert seen["shape"] == (1, 3, 128, 160) and [d.ood_score for d in dets] == [0.0, 0.1, 0.2]
    plain = YoloPoseDetector(copy.deepcopy(model), device="cpu", imgsz=IMGSZ, conf=0.0, max_det=3)
    assert all(d.ood_score is None for d in plain.detect_image("cam0", image))
