"""Capsule-capsule distance (shared/capsules.py, used by the shield) against a brute-force oracle.

Oracle: sample both segments densely (n points each) and take the smallest pairwise distance. It is
an upper bound of the true distance, and at most (|u| + |v|) / (2 (n - 1)) above it (the nearest grid
pair is within half a grid step on each segment), which is the tolerance used."""
from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from shared.capsules import capsule_distance, pairwise_capsule_clearance, segment_segment_distance

N = 401
coord = st.floats(-2.0, 2.0, allow_nan=False, width=64)
point = st.tuples(coord, coord, coord).map(np.array)
scale = st.floats(-3.0, 3.0, allow_nan=False)


def brute(a0, a1, b0, b1, n=N):
    s = np.linspace(0.0, 1.0, n)[:, None]
    pa = a0 + s * (a1 - a0)
    pb = b0 + s * (b1 - b0)
    # min over pairs without an n x n x 3 array: |pa|^2 + |pb|^2 - 2 pa.pb
    d2 = (pa * pa).sum(1)[:, None] + (pb * pb).sum(1)[None] - 2.0 * pa @ pb.T
    return float(np.sqrt(max(d2.min(), 0.0)))


def check(a0, a1, b0, b1):
    d = float(segment_segment_distance(a0, a1, b0, b1))
    bf = brute(a0, a1, b0, b1)
    tol = (np.linalg.norm(a1 - a0) + np.linalg.norm(b1 - b0)) / (2 * (N - 1)) + 1e-7
    assert d <= bf + 1e-7, (d, bf)  # closed form never above a distance that is attained
    assert bf - d <= tol, (d, bf, tol)  # ... and never below the true minimum
    # symmetric in the two segments and in each segment's direction
    assert np.isclose(d, float(segment_segment_distance(b1, b0, a1, a0)), atol=1e-9)


@settings(max_examples=120, deadline=None)
@given(point, point, point, point)
def test_random_segments(a0, a1, b0, b1):
    check(a0, a1, b0, b1)


@settings(max_examples=80, deadline=None)
@given(point, point, point, scale, scale)
@example(np.zeros(3), np.array([0.0, 1.0, 1.0]), np.array([0.0, 0.0, 1.0]), 0.0, 3.17706824e-45)  # a 3e-45 m segment
def test_parallel_segments(a0, a1, off, s0, s1):
    """b = a shifted by ``off`` with its own extent along the same direction (exactly parallel)."""
    u = a1 - a0
    check(a0, a1, a0 + off + s0 * u, a0 + off + s1 * u)


@settings(max_examples=80, deadline=None)
@given(point, point, scale, scale)
def test_collinear_segments(a0, a1, s0, s1):
    """Both on one line, overlapping or not (overlap: distance 0)."""
    u = a1 - a0
    check(a0, a1, a0 + s0 * u, a0 + s1 * u)
    lo, hi = sorted((s0, s1))
    if hi >= 0.0 and lo <= 1.0:
        assert float(segment_segment_distance(a0, a1, a0 + s0 * u, a0 + s1 * u)) <= 1e-9


@settings(max_examples=80, deadline=None)
@given(point, point, point)
def test_degenerate_segments(p, b0, b1):
    """Point vs segment and point vs point."""
    check(p, p, b0, b1)
    check(b0, b1, p, p)
    assert np.isclose(float(segment_segment_distance(p, p, b0, b0)), np.linalg.norm(p - b0), atol=1e-12)


def test_axis_aligned_parallel_overlap():
    """SaRA defect (shield.md §4.1): vertical link 0.3 m from a vertical torso axis must give 0.3 m."""
    d = segment_segment_distance(np.array([0.3, 0, 0.2]), np.array([0.3, 0, 1.0]),
                                 np.array([0.0, 0, 0.0]), np.array([0.0, 0, 1.5]))
    assert np.isclose(float(d), 0.3, atol=1e-12)
    c = capsule_distance(np.array([0.3, 0, 0.2]), np.array([0.3, 0, 1.0]), 0.1,
                         np.array([0.0, 0, 0.0]), np.array([0.0, 0, 1.5]), 0.217)
    assert np.isclose(float(c), 0.3 - 0.317, atol=1e-12)  # overlapping by 1.7 cm


def test_pairwise_matches_elementwise():
    rng = np.random.default_rng(0)
    a0, a1, b0, b1 = (rng.normal(size=(n, 3)) for n in (5, 5, 7, 7))
    ra, rb = rng.uniform(0, 0.2, 5), rng.uniform(0, 0.2, 7)
    m = pairwise_capsule_clearance(a0, a1, ra, b0, b1, rb)
    for i in range(5):
        for j in range(7):
            assert np.isclose(m[i, j], brute(a0[i], a1[i], b0[j], b1[j], 801) - ra[i] - rb[j], atol=4e-3)
