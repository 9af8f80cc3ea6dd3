"""SLU_2D on the YOLO26-pose head: the reduced model is the head's own keypoints, the SRFT sketch tracks
the dense oracle, the detector hook scores every kept detection, and the build CLI's tau is the
conformal quantile of its held-out scores.

Needs the optional extra (``.venv-yolo``, requirements-yolo.txt); skipped otherwise. Offline: a
random-weight yolo26n-pose from ultralytics' bundled yaml whose BatchNorm statistics are re-estimated on
synthetic images (freshly initialised, its features are ~0 for every input, so every image would give
the same score), 160 px letterbox, synthetic images of coloured shapes. Scores of random weights mean
nothing; these tests check the plumbing and the math.
"""
from __future__ import annotations

import copy
import json
import logging

import numpy as np
import pytest

from tests.pose2d.yolo_env import require_ultralytics

require_ultralytics("SLU_2D tests")
import cv2  # noqa: E402
import torch  # noqa: E402
from ultralytics.nn.tasks import PoseModel  # noqa: E402

from services.pose2d.slu_2d import (  # noqa: E402
    REDUCED_KPTS,
    Slu2dScorer,
    YoloPoseReduced,
    image_scores,
    list_images,
    main,
    split_images,
)
from services.pose2d.yolo_detector import YoloPoseDetector, letterbox  # noqa: E402
from shared.artefacts import basis_tau_path  # noqa: E402
from shared.ood_threshold import OodThreshold, conformal_quantile  # noqa: E402
from shared.slu import SluBasis, build_basis, jacobian, sha256_file  # noqa: E402

IMGSZ = 160
N_IMAGES = 16


def synth(i: int) -> np.ndarray:
    """A 200x150 BGR image: a colour gradient, 2-6 filled circles/rectangles, noise."""
    r = np.random.default_rng(100 + i)
    h, w = 150, 200
    y, x = np.mgrid[0:h, 0:w]
    gx, gy = r.uniform(-1.5, 1.5, 2)
    img = np.clip(r.uniform(0, 255, 3) + (gx * x + gy * y)[..., None], 0, 255).astype(np.uint8)
    for _ in range(int(r.integers(2, 7))):
        col = tuple(int(v) for v in r.integers(0, 256, 3))
        if r.random() < 0.5:
            cv2.circle(img, (int(r.integers(0, w)), int(r.integers(0, h))), int(r.integers(5, 40)), col, -1)
        else:
            p = r.integers(0, [w, h, w, h])
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), col, -1)
    return np.clip(img + r.normal(0, 8, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: the machine's 2 cores are shared, and oversubscribed forward AD is ~3x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def model(one_thread):
    torch.manual_seed(0)
    m = PoseModel("yolo26n-pose.yaml", nc=1, verbose=False)
    for mod in m.modules():  # cumulative BN statistics from a few images: non-degenerate features
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.reset_running_stats()
            mod.momentum = None
    xs = torch.stack([torch.from_numpy(np.ascontiguousarray(letterbox(synth(1000 + i), IMGSZ)[0][:, :, ::-1]
                                                           .transpose(2, 0, 1))).float() / 255.0 for i in range(8)])
    m.train()
    with torch.no_grad():
        m(xs)
    return m.eval()


@pytest.fixture(scope="module")
def images():
    return [synth(i) for i in range(N_IMAGES)]


def _detector(model, nms_free: bool = False, max_det: int = 4) -> YoloPoseDetector:
    return YoloPoseDetector(copy.deepcopy(model), device="cpu", imgsz=IMGSZ, conf=0.0, nms_free=nms_free,
                            max_det=max_det)


def _batch(reduced: YoloPoseReduced, det: YoloPoseDetector, imgs):
    rows = [reduced.prepare(det.preprocess(im)[0], None) for im in imgs]
    return tuple(torch.cat([r[i] for r in rows]) for i in range(len(rows[0])))


@pytest.mark.parametrize("nms_free", [False, True], ids=["nms", "nms_free"])
def test_reduced_outputs_are_the_kept_rows_keypoints(model, images, nms_free):
    """The linearised tail at each kept row's anchor reproduces that row's nose/wrist pixels."""
    det = _detector(model, nms_free)
    red = YoloPoseReduced(det.model)
    assert sum(v.numel() for v in red.params.values()) == 3 * (85 * 85 * 9 + 85 + 6 * 85 + 6)
    assert all("one2one_" in n for n in red.source_names.values()) == nms_free
    levels = set()
    for im in images[:6]:
        rows, _ = det.raw_rows(im)
        batch = red.prepare(det._last_input, torch.as_tensor(det.last_anchors))
        levels |= set(batch[1].argmax(1).tolist())
        stride = det.head.stride.numpy()[batch[1].argmax(1).numpy()]
        out = red.forward(red.params, *batch).numpy() * stride[:, None]  # grid cells -> letterbox px
        want = rows[:, 6:57].reshape(-1, 17, 3)[:, list(REDUCED_KPTS), :2].reshape(-1, 6)
        np.testing.assert_allclose(out, want, atol=1e-3 * IMGSZ)
        assert len(set(det.last_anchors.tolist())) == len(rows)
    assert len(levels) >= 2  # the anchors come from more than one pyramid level
    # the basis parameters are the fused ones, whether or not the model is fused
    um = copy.deepcopy(model)
    um.end2end = nms_free
    np.testing.assert_allclose(YoloPoseReduced(um).fingerprint(), red.fingerprint(), rtol=1e-5)


@pytest.fixture(scope="module")
def bases(model, images):
    det = _detector(model)
    red = YoloPoseReduced(det.model)
    batches = [_batch(red, det, images[:8])]
    sketched = build_basis(red, batches, k=20, s=20000, seed=0, progress=False)
    dense = build_basis(red, batches, k=20, s=None, seed=0, progress=False)
    return det, red, sketched, dense


def test_sketched_scores_track_the_dense_oracle(bases, images):
    det, red, sketched, dense = bases
    batch = _batch(red, det, images)
    s_sk = Slu2dScorer(det.model, sketched).slu.score_batch(batch).double().numpy()
    s_de = Slu2dScorer(det.model, dense).slu.score_batch(batch).double().numpy()
    total = jacobian(red, batch).double().square().sum((1, 2)).numpy()
    assert np.isfinite(s_sk).all() and (s_de > -1e-4 * total).all() and (s_de <= total * (1 + 1e-5)).all()
    assert np.corrcoef(s_sk, s_de)[0, 1] >= 0.95
    # ||J||^2 dominates both; the part the basis removes must agree too
    assert np.corrcoef(s_sk / total, s_de / total)[0, 1] >= 0.95
    # the basis explains its own GGN images (first 8) better than held-out ones
    rel = s_de / total
    assert rel[:8].mean() < rel[8:].mean() and rel[:8].min() < 0.01 < rel[8:].min()


def test_scorer_through_the_detector_hook(bases, images):
    det, red, sketched, _ = bases
    scorer = Slu2dScorer(det.model, sketched)
    fresh = np.concatenate([scorer.score_anchors(det.preprocess(im)[0], None) for im in images])
    tau = float(np.median(fresh))
    det.set_ood_scorer(scorer, tau)
    n, flagged, forwards = 0, 0, []
    counter = det.model.register_forward_hook(lambda *_: forwards.append(1))
    for im in images:
        forwards.clear()
        dets = det.detect_image("cam0", im)
        assert len(forwards) == 1  # the scorer reused the detector's own forward pass
        rows_x, anchors = det._last_input, det.last_anchors
        assert len(dets) == len(anchors) == 4
        scores = np.array([d.ood_score for d in dets], dtype=float)
        assert np.isfinite(scores).all() and (scores >= 0).all()
        # the cached features give the same numbers as a fresh backbone run
        np.testing.assert_allclose(scores, scorer.score_anchors(rows_x.clone(), anchors), rtol=1e-4, atol=1e-3)
        for d in dets:
            assert d.ood == (d.ood_score > tau) and d.ood_reason == ("slu_2d" if d.ood else "")
        n += len(dets)
        flagged += sum(d.ood for d in dets)
    counter.remove()
    assert n == 4 * N_IMAGES and 0 < flagged < n
    det.set_ood_scorer(None)
    scorer.close()


def test_build_cli_writes_artefacts_and_tau_is_the_conformal_quantile(model, images, tmp_path):
    for i, im in enumerate(images[:15]):
        cv2.imwrite(str(tmp_path / f"img{i:02d}.png"), im)
    ckpt = tmp_path / "pose.pt"
    torch.save({"model": copy.deepcopy(model)}, ckpt)
    out = tmp_path / "models" / "slu_2d.pt"
    main(["build", "--weights", str(ckpt), "--images", str(tmp_path), "--out", str(out), "--k", "12",
          "--s", "8000", "--n-ggn", "6", "--n-cal", "9", "--eps-ood", "0.2", "--imgsz", str(IMGSZ),
          "--description", "synthetic shapes", "--no-progress"])
    basis = SluBasis.load(out)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["weights_sha256"] == sha256_file(ckpt) and meta["data"]["description"] == "synthetic shapes"
    assert meta["k"] == 12 and meta["s"] == 8000 and meta["n_ggn"] == 6 and meta["imgsz"] == IMGSZ
    tau = OodThreshold.load(basis_tau_path(out))
    blob = json.loads(basis_tau_path(out).read_text())
    assert blob["weights_sha256"] == sha256_file(ckpt) and blob["hyper"]["k"] == 12 and tau.n_cal == 9
    det = YoloPoseDetector(str(ckpt), device="cpu", imgsz=IMGSZ)
    scorer = Slu2dScorer.load(det.model, out, imgsz=IMGSZ, weights=ckpt)
    assert scorer.tau is not None and scorer.slu.basis.p == basis.p
    ggn, cal = split_images(list_images(str(tmp_path)), 6, 9, 0)
    assert not set(ggn) & set(cal) and len(cal) == 9
    scores = image_scores(det, scorer, cal, progress=False)
    assert np.isfinite(tau.tau) and tau.tau == pytest.approx(conformal_quantile(scores, 0.2), rel=1e-6)
    assert tau.tau in scores.astype(np.float64) or np.isclose(scores, tau.tau, rtol=1e-6).any()
    scorer.close()
    with pytest.raises(ValueError, match="imgsz"):
        Slu2dScorer.load(det.model, out, imgsz=320)
    # the service wiring: --slu-2d-basis / HRC_POSE2D_SLU_2D_BASIS gives the detector the scorer and tau
    from services.pose2d.config import Pose2DSettings
    from services.pose2d.service import make_detector

    settings = Pose2DSettings(backend="yolo", weights=str(ckpt), device="cpu", imgsz=IMGSZ, conf=0.0,
                              cross_view="fixed", slu_2d_basis=str(out))
    live = make_detector(settings, None, logging.getLogger("test"))
    assert isinstance(live.ood_scorer, Slu2dScorer) and live.ood_tau == tau.tau
    dets = live.detect_image("cam0", images[0])
    assert dets and all(d.ood_score is not None and d.ood == (d.ood_score > tau.tau) for d in dets)
    with pytest.raises(ValueError, match="backend='yolo'"):
        Pose2DSettings(slu_2d_basis=str(out))
    basis_tau_path(out).unlink()
    with pytest.raises(FileNotFoundError, match="never hand-set"):
        make_detector(settings, None, logging.getLogger("test"))
    other = copy.deepcopy(model)
    with torch.no_grad():
        other.model[-1].cv4_kpts[0].bias.add_(1.0)
    with pytest.raises(ValueError, match="other pose-head weights"):
        Slu2dScorer.load(YoloPoseDetector(other, device="cpu", imgsz=IMGSZ).model, out, imgsz=IMGSZ, require_tau=False)
