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

    Closest points a0 + s u and b0 + t v with (s, t) in the unit square: s from the two lines'
    stationary point, clamped; t = the projection of that point onto the second segment; where t
    had to be clamped, s is re-projected from the clamped end. The minimum of the convex squared
    distance over the square lies on the edge the clamping selects, so this is exact (the usual
    clamped closest-point construction, e.g. Ericson, Real-Time Collision Detection, 5.1.9).
    Parallel lines (tiny determinant) start from s = 0; point segments (zero length) are handled.
    One norm per pair: the shield evaluates hundreds of pairs each 10 ms cycle."""
    a0, a1, b0, b1 = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (a0, a1, b0, b1)))
    u, v, w = a1 - a0, b1 - b0, a0 - b0
    uu, vv, uv = (u * u).sum(-1), (v * v).sum(-1), (u * v).sum(-1)
    uw, vw = (u * w).sum(-1), (v * w).sum(-1)
    has_u, has_v = uu > 0.0, vv > 0.0
    det = uu * vv - uv * uv
    crossing = has_u & has_v & (det > _EPS * np.maximum(uu * vv, _EPS))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crossing, np.clip((uv * vw - vv * uw) / np.where(crossing, det, 1.0), 0.0, 1.0), 0.0)
        # second segment a point: t = 0 and s the projection of b0 onto the first
        s = np.where(has_u & ~has_v, np.clip(-uw / np.where(has_u, uu, 1.0), 0.0, 1.0), s)
        t_free = np.where(has_v, (uv * s + vw) / np.where(has_v, vv, 1.0), 0.0)
        t = np.clip(t_free, 0.0, 1.0)
        s = np.where(has_u & (t != t_free), np.clip((uv * t - uw) / np.where(has_u, uu, 1.0), 0.0, 1.0), s)
    d = w + s[..., None] * u - t[..., None] * v
    return np.sqrt((d * d).sum(-1))


def capsule_distance(a0, a1, ra, b0, b1, rb) -> np.ndarray:
    """Signed clearance between capsules (negative: they overlap)."""
    return segment_segment_distance(a0, a1, b0, b1) - np.asarray(ra) - np.asarray(rb)


def pairwise_capsule_clearance(
    a0: np.ndarray, a1: np.ndarray, ra: np.ndarray, b0: np.ndarray, b1: np.ndarray, rb: np.ndarray
) -> np.ndarray:
    """Clearance matrix [N, M] between capsule sets A [N] and B [M]."""
    d = segment_segment_distance(a0[:, None], a1[:, None], b0[None], b1[None])
    return d - ra[:, None] - rb[None, :]
