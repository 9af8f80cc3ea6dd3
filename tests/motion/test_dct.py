"""DCT: orthonormal matrix, exact round trip, truncation error falls with K."""
from __future__ import annotations

import numpy as np
import torch

from services.motion.dct import dct, dct_matrix, idct


def test_orthonormal() -> None:
    d = dct_matrix(50)
    np.testing.assert_allclose(d @ d.T, np.eye(50), atol=1e-12)


def test_matches_scipy_dct_ii_ortho() -> None:
    from scipy.fft import dct as sdct

    x = np.random.default_rng(0).normal(size=(50, 7))
    np.testing.assert_allclose(dct_matrix(50) @ x, sdct(x, type=2, norm="ortho", axis=0), atol=1e-12)


def test_round_trip_and_truncation() -> None:
    x = torch.randn(4, 50, 39, dtype=torch.float64).cumsum(1)  # smooth-ish random walks
    full = torch.tensor(dct_matrix(50))
    torch.testing.assert_close(idct(dct(x, full), full), x, atol=1e-10, rtol=0)
    errs = [float((idct(dct(x, full[:k]), full[:k]) - x).abs().mean()) for k in (5, 10, 25, 40)]
    assert all(a > b for a, b in zip(errs, errs[1:]))
