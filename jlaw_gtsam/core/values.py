"""Small helpers between gtsam.Values and numpy arrays."""

from __future__ import annotations

from collections.abc import Iterable

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name

#: the value types J-LAW graphs hold, in the order they are tried
VALUE_TYPES = ("Pose3", "Pose2", "Vector")


def value_type(values: gtsam.Values, key: int) -> str:
    """Which of `VALUE_TYPES` the value of ``key`` is (Values does not say)."""
    for name in VALUE_TYPES:
        try:
            getattr(values, f"at{name}")(key)
            return name
        except RuntimeError:
            continue
    raise JlawError(f"variable {key_name(key)} is neither a Pose3, a Pose2 nor a vector")


def subset(values: gtsam.Values, keys: Iterable[int]) -> gtsam.Values:
    """A new Values with only ``keys`` (poses and vectors)."""
    out = gtsam.Values()
    for k in keys:
        if not values.exists(k):
            raise JlawError(f"no value for variable {key_name(k)}")
        out.insert(k, getattr(values, f"at{value_type(values, k)}")(k))
    return out


def stack_vectors(values: gtsam.Values, keys) -> np.ndarray:
    return np.stack([values.atVector(k) for k in keys])


def stack_poses(values: gtsam.Values, keys) -> np.ndarray:
    return np.stack([values.atPose3(k).matrix() for k in keys])


def insert_vectors(values: gtsam.Values, keys, array) -> gtsam.Values:
    """Insert or overwrite one vector per key from the rows of ``array``."""
    for k, row in zip(keys, np.asarray(array, dtype=float)):
        values.insert_or_assign(k, row)
    return values
