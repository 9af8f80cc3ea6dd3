"""What a detector reports is vetted before triangulation: a zero, negative or asymmetric keypoint
covariance, a NaN confidence or a NaN OOD score must not give a valid, over-confident pose or fail the tick."""
from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import pytest

from services.pose2d.config import Pose2DSettings
from services.pose2d.detector import MIN_KEYPOINT_VAR_PX2, Detection2D, StereoInput, vetted
from services.pose2d.service import Pose2DNode
from shared.metrics import Counters
from tests.pose2d.rig import STANDING, project, rig, sim_truth


def det(cov=None, conf=0.95, ood_score=None) -> Detection2D:
    uv = project(rig().cameras[0], STANDING)
    cov = np.tile(9.0 * np.eye(2), (13, 1, 1)) if cov is None else np.asarray(cov, float)
    return Detection2D(cam="left", keypoints=uv, cov=cov, confidence=np.full(13, conf), box=np.array([0, 0, 9, 9.0]),
                       score=0.9, source="test", ood_score=ood_score)


def test_a_sound_detection_passes_unchanged():
    d = det(ood_score=0.2)
    assert vetted(d) is d


@pytest.mark.parametrize("cov", [np.zeros((13, 2, 2)), np.tile(-25.0 * np.eye(2), (13, 1, 1)),
                                 np.tile([[9.0, 500.0], [-500.0, 9.0]], (13, 1, 1)),
                                 np.tile([[np.nan, 0.0], [0.0, 9.0]], (13, 1, 1))])
def test_an_impossible_covariance_makes_the_view_ood(cov):
    v = vetted(det(cov=cov))
    assert v.ood and v.ood_reason == "invalid_cov"


def test_a_sub_pixel_variance_is_raised_to_the_floor_and_other_fields_are_made_safe():
    cov = np.tile(np.diag([0.01, 4.0]), (13, 1, 1))
    v = vetted(det(cov=cov))
    assert not v.ood and np.allclose(v.cov[:, 0, 0], MIN_KEYPOINT_VAR_PX2) and np.allclose(v.cov[:, 1, 1], 4.0)
    v = vetted(det(conf=np.nan, ood_score=np.nan))
    assert (v.confidence == 0).all() and v.ood_score is None and v.ood and v.ood_reason == "invalid_score"


class Corrupting:
    """The node's simulated detector, with one view's output changed the way a broken backend would."""

    def __init__(self, inner, change):
        self.inner, self.change, self.source = inner, change, inner.source

    def detect(self, tick):
        dets = self.inner.detect(tick)
        return {c: [self.change(d) if c == "left" else d for d in ds] for c, ds in dets.items()}

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.parametrize("change, reasons", [
    (lambda d: dataclasses.replace(d, cov=np.zeros_like(d.cov)), {"invalid_cov"}),
    # no keypoint to trust: no ray from that view either, so the person is kept as seen by one camera
    (lambda d: dataclasses.replace(d, confidence=np.full(13, np.nan)), {"low_confidence", "single_view"}),
    (lambda d: dataclasses.replace(d, ood_score=float("nan")), {"invalid_score"}),
])
def test_the_node_publishes_no_valid_pose_from_a_broken_view(client_factory, change, reasons):
    calib = rig()
    counters = Counters()
    node = Pose2DNode(client_factory(), Pose2DSettings(ood_rate=0.0, cross_view="fixed"), calib, counters,
                      logging.getLogger("test.pose2d"), "vettest")
    node.detector = Corrupting(node.detector, change)
    try:
        tr = sim_truth(calib, STANDING, 0, stamp=time.time())
        poses = node.on_tick(StereoInput(stamp=tr.stamp, seq=0, cams=node.estimator.cams, truths=(tr,)))
    finally:
        node.close()
    assert len(poses) == 1 and poses[0].ood and reasons & set(poses[0].ood_reason.split(",")), poses[0]
    assert counters.get("pose2d.internal_error") == 0 and counters.get("published.roster") == 1
