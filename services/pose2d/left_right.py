"""Which labelling of a stereo pair is right: as detected, or with one view's left and right exchanged.

A 2D pose detector can swap a person's left and right joints in one view (a known failure for people seen
from behind or side-on), and does not say so. Where the two cameras see the person from similar heights both
labellings satisfy the epipolar constraint about equally well by the association's median distance,
and the swapped one triangulates 0.5-1.8 m wrong with small covariances. In this order:

1. **Harmless.** If the mirrored triangulation lies inside the as-detected pose's own :data:`HARMLESS_Q`
   ellipsoid (chi-square, 3 dof, under its triangulation covariance) at every joint, as for a person seen
   side-on, the published uncertainty covers either labelling: as detected.
2. **Epipolar test.** Per joint, the Sampson epipolar chi-square under both views' 2D covariances
   (epipolar.py) has one degree of freedom for a correct match. Each labelling's sum over the n left/right joints confident in both
   views (each joint capped at :data:`CHI2_CAP`, 4 sigma, so one occluded joint cannot decide) is tested
   against chi-square(n): a labelling the test accepts (below the :data:`ACCEPT_Q` quantile) wins over one it
   rejects (above :data:`REJECT_Q`). When both are accepted the swap left the views consistent (left and right
   joints at equal image heights) and the test says nothing; when both are rejected the sigmas are wrong.
   The covariances are the detector's (as vetted, before the uncertainty model's scaling): sigmas off by a
   factor make the test decide less often, not wrongly, as long as the true labelling stays accepted.
3. **The track.** The labelling whose triangulation lies nearer the person's last valid pose (extrapolated
   to now), by :data:`TRACK_MARGIN` of the labellings' own squared separation, wins: limbs move a few
   centimetres between frames, the labellings differ by decimetres.
4. **Anatomy.** If exactly one labelling keeps the shoulder keypoints within :data:`MAX_SHOULDER_M` and the
   hip keypoints within :data:`MAX_HIP_M` of each other, it wins. A swap seen by side-by-side cameras moves
   one side's joints towards the cameras and the other's away, by about 2 Z w / b (Z depth, w the joints'
   lateral separation, b the baseline): for a person facing the rig, a torso a metre deep. This settles the
   frontal poses the epipolar test cannot.

If none decides, the pair is ``ambiguous`` and its pose is published OOD (``lr_ambiguous``): a pose
that may be a metre off is never valid.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Literal

import numpy as np
from scipy.stats import chi2

from services.pose2d.epipolar import block_diagonal, epipolar_chi2
from shared.joints import JOINT_INDEX as J
from shared.joints import MIRROR_INDEX, NUM_JOINTS

CHI2_CAP = 16.0  # per-joint cap on the epipolar chi-square (4 sigma): an outlier joint counts at most this
ACCEPT_Q = 0.99  # chi-square(n) quantile below which a labelling explains the views
REJECT_Q = 0.999  # and above which it does not
HARMLESS_Q = 0.99  # the other labelling inside this ellipsoid of the as-detected pose at every joint: no matter
TRACK_MARGIN = 0.5  # the track's pose must lie this much nearer one labelling (track_vote's t, in [-1, 1] on the segment)
# No adult's shoulder (hip) keypoints lie farther apart: biacromial breadth, across the outer ends of the
# shoulder blades, is about 0.4 m in adult men and rarely near 0.5 m, and the keypoints sit inside it; hip
# joint centres are about 0.2-0.3 m apart. The slack covers triangulation noise of centimetres per joint.
MAX_SHOULDER_M = 0.55
MAX_HIP_M = 0.45
MIRROR = np.array(MIRROR_INDEX)

Labelling = Literal["as_detected", "mirrored", "ambiguous"]


def epipolar_sums(F: np.ndarray, uv1: np.ndarray, cov1: np.ndarray, conf1: np.ndarray, uv2: np.ndarray,
                  cov2: np.ndarray, conf2: np.ndarray, min_confidence: float) -> tuple[float, float, int]:
    """Capped chi-square sums as detected and with view 2 mirrored, over the n left/right joints confident
    in both views under both labellings (the head scores the same either way), and n."""
    ok = (conf1 >= min_confidence) & (conf2 >= min_confidence) & (conf2[MIRROR] >= min_confidence)
    ok &= MIRROR != np.arange(NUM_JOINTS)
    if not ok.any():
        return 0.0, 0.0, 0
    plain = epipolar_chi2(F, uv1[ok], uv2[ok], block_diagonal(cov1[ok], cov2[ok]))
    m = MIRROR[ok]
    mirror = epipolar_chi2(F, uv1[ok], uv2[m], block_diagonal(cov1[ok], cov2[m]))
    return float(np.minimum(plain, CHI2_CAP).sum()), float(np.minimum(mirror, CHI2_CAP).sum()), int(ok.sum())


@lru_cache(maxsize=64)
def _chi2_quantile(q: float, dof: int) -> float:
    return float(chi2.ppf(q, dof))


def epipolar_test(s_plain: float, s_mirror: float, n: int) -> Labelling:
    """The labelling chi-square(n) accepts when it rejects the other, else ambiguous (step 2)."""
    if n == 0:
        return "ambiguous"
    accept, reject = _chi2_quantile(ACCEPT_Q, n), _chi2_quantile(REJECT_Q, n)
    if s_plain <= accept and s_mirror >= reject:
        return "as_detected"
    if s_mirror <= accept and s_plain >= reject:
        return "mirrored"
    return "ambiguous"


def track_vote(X_plain: np.ndarray, X_mirror: np.ndarray, reference: np.ndarray | None) -> Labelling:
    """The labelling whose joints [J, 3] lie nearer the track's extrapolated last valid pose [J, 3], by at
    least :data:`TRACK_MARGIN` of their own squared separation (joints finite in all three), else ambiguous.

    t = (|Xm - ref|^2 - |Xp - ref|^2) / |Xm - Xp|^2 is +1 with the reference on the as-detected pose, -1 on
    the mirrored one, and the reference's own error across the two (a stale pose, limbs moving) cancels
    except along their difference."""
    if reference is None:
        return "ambiguous"
    ok = np.isfinite(X_plain).all(1) & np.isfinite(X_mirror).all(1) & np.isfinite(reference).all(1)
    sep = float(np.sum((X_plain[ok] - X_mirror[ok]) ** 2)) if ok.any() else 0.0
    if sep <= 0.0:
        return "ambiguous"
    t = (float(np.sum((X_mirror[ok] - reference[ok]) ** 2)) - float(np.sum((X_plain[ok] - reference[ok]) ** 2))) / sep
    if t >= TRACK_MARGIN:
        return "as_detected"
    if t <= -TRACK_MARGIN:
        return "mirrored"
    return "ambiguous"


def anatomically_plausible(X: np.ndarray) -> bool:
    """Shoulder and hip keypoints [J, 3] no farther apart than a person's can be (NaN: not plausible)."""
    shoulders = float(np.linalg.norm(X[J["l_shoulder"]] - X[J["r_shoulder"]]))
    hips = float(np.linalg.norm(X[J["l_hip"]] - X[J["r_hip"]]))
    return shoulders <= MAX_SHOULDER_M and hips <= MAX_HIP_M


def harmless(X_plain: np.ndarray, C_plain: np.ndarray, X_mirror: np.ndarray) -> bool:
    """Every mirrored joint inside the as-detected joint's :data:`HARMLESS_Q` ellipsoid (step 1)."""
    d = X_mirror - X_plain
    if not np.isfinite(d).all() or not np.isfinite(C_plain).all():
        return False
    try:
        m2 = np.einsum("ji,ji->j", d, np.linalg.solve(C_plain, d[..., None])[..., 0])
    except np.linalg.LinAlgError:
        return False
    return bool((m2 <= _chi2_quantile(HARMLESS_Q, 3)).all())


def choose_labelling(sums: tuple[float, float, int], X_plain: np.ndarray, C_plain: np.ndarray, X_mirror: np.ndarray,
                     reference: np.ndarray | None) -> tuple[Labelling, str]:
    """The labelling of a pair both of whose labellings pass the association gate, and the step that chose it
    (``harmless``, ``epipolar``, ``track``, ``anatomy``, or ``none`` for ambiguous); see the module docstring.
    ``sums``: :func:`epipolar_sums`; X [J, 3] the triangulations, C_plain [J, 3, 3] the as-detected one's
    covariance; ``reference`` the track's last valid pose or None."""
    if harmless(X_plain, C_plain, X_mirror):
        return "as_detected", "harmless"
    steps: tuple[tuple[str, Labelling], ...] = (("epipolar", epipolar_test(*sums)),
                                               ("track", track_vote(X_plain, X_mirror, reference)))
    for step, label in steps:
        if label != "ambiguous":
            return label, step
    plain_ok, mirror_ok = anatomically_plausible(X_plain), anatomically_plausible(X_mirror)
    if plain_ok != mirror_ok:
        return ("as_detected" if plain_ok else "mirrored"), "anatomy"
    return "ambiguous", "none"
