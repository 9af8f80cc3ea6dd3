"""Capsule geometry (segment + radius): body parts of the human and links of the robot.

A capsule is the set of points within ``r`` of the segment a-b. Two capsules are disjoint iff the
segment-segment distance exceeds r1 + r2. Exact closed form, vectorised; degenerate (point) and
parallel segments included."""
from __future__ import annotations

import numpy as np

_EPS = 1e-12


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p [..., 3] to segments a-b [..., 3] (broadcast)."""
    ab = b - a
    denom = (ab * ab).sum(-1)
    num = ((p - a) * ab).sum(-1)
    # Exact for any non-zero length (no absolute floor: a 1 um segment is still a segment).
    t = np.clip(np.divide(num, denom, out=np.zeros(np.broadcast(num, denom).shape), where=denom > 0), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def segment_segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Minimum distance between segments a0-a1 and b0-b1 ([..., 3], broadcast).

    Minimises |a0 + s u - b0 - t v| over the unit square: the interior stationary point when the lines
    are not parallel, else (and always, as a safeguard) the four endpoint-to-segment distances; the
    minimum of the candidates is exact because the minimum lies either inside or on the boundary."""
    a0, a1, b0, b1 = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (a0, a1, b0, b1)))
    u, v, w = a1 - a0, b1 - b0, a0 - b0
    uu, vv, uv = (u * u).sum(-1), (v * v).sum(-1), (u * v).sum(-1)
    uw, vw = (u * w).sum(-1), (v * w).sum(-1)
    det = uu * vv - uv * uv
    ok = det > _EPS * np.maximum(uu * vv, _EPS)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ok, (uv * vw - vv * uw) / np.where(ok, det, 1.0), 0.0)
        t = np.where(ok, (uu * vw - uv * uw) / np.where(ok, det, 1.0), 0.0)
    inside = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    d_in = np.linalg.norm(w + s[..., None] * u - t[..., None] * v, axis=-1)
    d_edges = np.minimum.reduce([
        point_segment_distance(a0, b0, b1),
        point_segment_distance(a1, b0, b1),
        point_segment_distance(b0, a0, a1),
        point_segment_distance(b1, a0, a1),
    ])
    return np.where(inside, np.minimum(d_in, d_edges), d_edges)


def capsule_distance(a0, a1, ra, b0, b1, rb) -> np.ndarray:
    """Signed clearance between capsules (negative: they overlap)."""
    return segment_segment_distance(a0, a1, b0, b1) - np.asarray(ra) - np.asarray(rb)


def pairwise_capsule_clearance(
    a0: np.ndarray, a1: np.ndarray, ra: np.ndarray, b0: np.ndarray, b1: np.ndarray, rb: np.ndarray
) -> np.ndarray:
    """Clearance matrix [N, M] between capsule sets A [N] and B [M]."""
    d = segment_segment_distance(a0[:, None], a1[:, None], b0[None], b1[None])
    return d - ra[:, None] - rb[None, :]
