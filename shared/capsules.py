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
    stationary point, clamped; t = the projection of that point onto the second segment, clamped;
    then s re-projected from that t. The minimum of the convex squared distance over the square lies
    on the edge the clamping selects, so this is exact (the clamped closest-point construction, e.g.
    Ericson, Real-Time Collision Detection, 5.1.9). Where the determinant is too small to trust
    (parallel or nearly parallel lines, very short segments) s starts from 0 and the four
    endpoint-to-segment distances are taken as well, so those pairs are never above the endpoint form;
    a zero-length segment needs neither (the result is the other segment's projection of the point).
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
        t = np.clip(np.where(has_v, (uv * s + vw) / np.where(has_v, vv, 1.0), 0.0), 0.0, 1.0)
        # s re-projected from the chosen t: unchanged where (s, t) is already the minimum, the right
        # edge where t was clamped, and what makes (nearly) parallel and point segments exact
        s = np.where(has_u, np.clip((uv * t - uw) / np.where(has_u, uu, 1.0), 0.0, 1.0), s)
    d = w + s[..., None] * u - t[..., None] * v
    out = np.sqrt((d * d).sum(-1))
    flat = has_u & has_v & ~crossing  # a point segment is already exact: the other's projection of it
    if flat.any():  # (nearly) parallel or very short segments, rare: also the four endpoint distances
        i = np.nonzero(flat.ravel())[0]
        p0, p1, q0, q1 = (x.reshape(-1, 3)[i] for x in (a0, a1, b0, b1))
        ends = np.minimum.reduce([point_segment_distance(p0, q0, q1), point_segment_distance(p1, q0, q1),
                                  point_segment_distance(q0, p0, p1), point_segment_distance(q1, p0, p1)])
        out = out.reshape(-1)
        out[i] = np.minimum(out[i], ends)
        out = out.reshape(flat.shape)
    return out


def capsule_distance(a0, a1, ra, b0, b1, rb) -> np.ndarray:
    """Signed clearance between capsules (negative: they overlap)."""
    return segment_segment_distance(a0, a1, b0, b1) - np.asarray(ra) - np.asarray(rb)


def pairwise_capsule_clearance(
    a0: np.ndarray, a1: np.ndarray, ra: np.ndarray, b0: np.ndarray, b1: np.ndarray, rb: np.ndarray
) -> np.ndarray:
    """Clearance matrix [N, M] between capsule sets A [N] and B [M]."""
    d = segment_segment_distance(a0[:, None], a1[:, None], b0[None], b1[None])
    return d - ra[:, None] - rb[None, :]
