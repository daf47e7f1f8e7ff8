"""Shared test setup: torch on one thread (the machines are small and shared) and the helper modules in tests/."""

from __future__ import annotations

import pytest
import torch
from swm_support import swm, swm_lewm  # noqa: F401  (fixtures of the stable-worldmodel interop tests)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
