"""Shared test setup: torch on one thread (the machines are small and shared), IEEE floating point in every
test, and the helper modules in tests/."""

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


@pytest.fixture(autouse=True)
def _ieee_denormals():
    """Every test starts with subnormal floats on: a shared library built with -ffast-math, loaded by an earlier
    test in the same worker process (the order depends on how pytest-xdist deals files out), turns on
    flush-to-zero for the whole process, and hypothesis' float strategies then refuse to run."""
    torch.set_flush_denormal(False)
