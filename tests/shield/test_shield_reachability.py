"""shared.reachability.interval_covers (added for the shield's batched tube) equals interval_cover."""
from __future__ import annotations

import numpy as np

from shared.reachability import interval_cover, interval_covers


def test_batched_interval_cover_matches_the_scalar_one():
    rng = np.random.default_rng(2)
    t = np.arange(11) * 0.04
    centers = rng.normal(size=(11, 21, 2, 3))
    radii = rng.uniform(0.05, 0.3, (11, 21))
    for _ in range(20):
        valid = rng.uniform(size=11) < 0.7
        valid[0] = True
        ta = np.sort(rng.uniform(0, 0.6, 30))
        tb = ta + rng.uniform(0, 0.05, 30)
        c, r = interval_covers(ta, tb, t, centers, radii, valid, 2.0)
        for i in range(30):
            ci, ri = interval_cover(ta[i], tb[i], t, centers, radii, valid, 2.0)
            assert np.array_equal(c[i], ci) and np.allclose(r[i], ri)
    valid = np.ones(11, bool)
    valid[0] = False
    assert interval_covers(np.array([0.01]), np.array([0.02]), t, centers, radii, valid, 2.0) is None
