"""Small helpers between gtsam.Values and numpy arrays."""

from __future__ import annotations

import gtsam
import numpy as np

from jlaw_gtsam.errors import JlawError
from jlaw_gtsam.keys import POSE_CHAR, key_char, key_name


def subset(values: gtsam.Values, keys) -> gtsam.Values:
    """A new Values with only ``keys`` (poses and vectors)."""
    out = gtsam.Values()
    for k in keys:
        if not values.exists(k):
            raise JlawError(f"no value for variable {key_name(k)}")
        if key_char(k) == POSE_CHAR:
            out.insert(k, values.atPose3(k))
        else:
            out.insert(k, values.atVector(k))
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
