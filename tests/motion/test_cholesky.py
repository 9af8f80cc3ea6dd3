"""NLL parity with torch.distributions, gradcheck, bounded parametrisation."""
from __future__ import annotations

import torch
from torch.distributions import MultivariateNormal

from services.motion.cholesky import bounded_cholesky, gaussian_nll, mahalanobis_sq


def _random(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(n, 6, generator=g, dtype=torch.float64) * 2
    chol = bounded_cholesky(raw, 1e-3, 3.0)
    mean = torch.randn(n, 3, generator=g, dtype=torch.float64)
    y = mean + 0.1 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    return y, mean, chol


def test_nll_matches_multivariate_normal() -> None:
    y, mean, chol = _random(500)
    ref = -MultivariateNormal(mean, scale_tril=chol).log_prob(y)
    torch.testing.assert_close(gaussian_nll(y, mean, chol), ref, atol=1e-10, rtol=1e-10)
    maha = torch.linalg.solve_triangular(chol, (y - mean).unsqueeze(-1), upper=False).pow(2).sum((-1, -2))
    torch.testing.assert_close(mahalanobis_sq(y, mean, chol), maha, atol=1e-9, rtol=1e-9)


def test_gradcheck() -> None:
    g = torch.Generator().manual_seed(1)
    raw = torch.randn(4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    mean = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(4, 3, generator=g, dtype=torch.float64)

    def f(r: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        return gaussian_nll(y, m, bounded_cholesky(r, 1e-3, 3.0))

    assert torch.autograd.gradcheck(f, (raw, mean))


def test_bounded_factor_is_valid_and_std_exact() -> None:
    raw = torch.tensor([[-50.0, 0.0, 50.0, 100.0, -100.0, 7.0]], dtype=torch.float64)
    chol = bounded_cholesky(raw, 1e-3, 3.0)
    assert torch.all(torch.triu(chol[0], 1) == 0)
    assert torch.all(torch.diagonal(chol[0]) > 0)
    sig = chol @ chol.transpose(-1, -2)
    expected = 1e-3 + torch.nn.functional.softplus(raw[0, :3])
    torch.testing.assert_close(torch.sqrt(torch.diagonal(sig[0])), expected)
    assert torch.linalg.eigvalsh(sig[0]).min() > 0
    # A 3 m residual with the tightest σ stays finite in float32 (pitfall in motion_model.md §4).
    nll = gaussian_nll(torch.full((1, 3), 3.0), torch.zeros(1, 3), chol.float())
    assert torch.isfinite(nll).all()


def test_nll_grows_with_mahalanobis() -> None:
    chol = bounded_cholesky(torch.zeros(1, 6), 1e-3, 3.0)
    vals = [float(gaussian_nll(torch.tensor([[r, 0.0, 0.0]]), torch.zeros(1, 3), chol)) for r in (0.0, 0.5, 1.0, 2.0)]
    assert vals == sorted(vals)
