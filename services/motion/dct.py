"""Orthonormal DCT-II over time (Mao et al. 2019/2020; siMLPe): coefficients ordered low -> high.

D[k, n] = c_k cos(π (n + ½) k / N), c_0 = √(1/N), c_k = √(2/N); D Dᵀ = I, so the inverse is Dᵀ.
"""
from __future__ import annotations

import numpy as np
import torch


def dct_matrix(n: int) -> np.ndarray:
    """[n, n] float64 orthonormal DCT-II matrix (rows = frequencies)."""
    k = np.arange(n)[:, None]
    t = np.arange(n)[None, :]
    mat = np.sqrt(2.0 / n) * np.cos(np.pi * (t + 0.5) * k / n)
    mat[0] /= np.sqrt(2.0)
    return mat


def dct(x: torch.Tensor, mat: torch.Tensor) -> torch.Tensor:
    """Coefficients [B, K, C] of signals [B, N, C]; ``mat`` is the first K rows of D [K, N]."""
    return torch.matmul(mat, x)


def idct(coeffs: torch.Tensor, mat: torch.Tensor) -> torch.Tensor:
    """Signals [B, N, C] from K coefficients [B, K, C]; ``mat`` = first K rows of D [K, N]."""
    return torch.matmul(mat.transpose(0, 1), coeffs)
