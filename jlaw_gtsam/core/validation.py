"""Checks of user input that many layers share, each raising a `JlawError` that names the input.

GTSAM accepts wrong shapes and non-finite numbers silently (or crashes), so
everything a user hands the library goes through one of these first.
"""

from __future__ import annotations

import math

import numpy as np

from jlaw_gtsam.core.errors import JlawError


def check_key(key, what: str) -> int:
    """An integer gtsam key (a ``Symbol`` value such as ``Z(3)``)."""
    if isinstance(key, bool) or not isinstance(key, (int, np.integer)):
        raise JlawError(f"{what} must be an integer gtsam key (e.g. Z(3)), got {key!r}")
    return int(key)


def check_vector(v, what: str, dim: int | None = None) -> np.ndarray:
    """A finite 1-D float64 vector, of length ``dim`` when given."""
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise JlawError(f"{what} must be a numeric vector") from None
    if arr.ndim != 1:
        raise JlawError(f"{what} must be 1-D, got shape {arr.shape}")
    if dim is not None and arr.shape[0] != dim:
        raise JlawError(f"{what} has length {arr.shape[0]}, expected {dim}")
    if not np.all(np.isfinite(arr)):
        raise JlawError(f"{what} contains NaN or Inf")
    return arr


def check_array(a, what: str, ndim: int, length: int | None = None) -> np.ndarray:
    """A finite float64 array of ``ndim`` dimensions (and ``length`` rows when given); names bad rows."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != ndim:
        raise JlawError(f"{what} must have {ndim} dimensions, got shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise JlawError(f"{what} has {arr.shape[0]} rows, expected {length}")
    if not np.all(np.isfinite(arr)):
        bad = np.nonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1))[0]
        raise JlawError(f"{what} contains NaN or Inf at rows {bad[:5].tolist()}")
    return arr


def check_positive(value, what: str) -> float:
    """A positive finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise JlawError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise JlawError(f"{what} must be positive and finite, got {value!r}")
    return v


def check_int(value, what: str, low: int | None = None, high: int | None = None) -> int:
    """An integer in [low, high] (either bound optional)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if not (isinstance(value, float) and value.is_integer()):
            raise JlawError(f"{what} must be an integer, got {value!r}")
    v = int(value)
    if low is not None and v < low:
        raise JlawError(f"{what} must be at least {low}, got {v}")
    if high is not None and v > high:
        raise JlawError(f"{what} must be at most {high}, got {v}")
    return v


def check_rate(value, what: str) -> float:
    """A number in [0, 1): a dropout or other probability that must leave something."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise JlawError(f"{what} must be in [0, 1), got {value!r}")
    v = float(value)
    if not 0.0 <= v < 1.0:  # NaN fails too
        raise JlawError(f"{what} must be in [0, 1), got {value!r}")
    return v


__all__ = ["check_key", "check_vector", "check_array", "check_positive", "check_int", "check_rate"]
