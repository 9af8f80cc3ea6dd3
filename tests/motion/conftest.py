"""Shared fixtures: skip data-dependent tests with a clear reason when H3.6M is absent."""
from __future__ import annotations

import pytest
import torch

from shared.h36m import ENV_VAR, data_available

requires_h36m = pytest.mark.skipif(
    not data_available(),
    reason=f"Human3.6M exp-map data not found (set {ENV_VAR}; see shared/h36m/dataset.py)",
)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
