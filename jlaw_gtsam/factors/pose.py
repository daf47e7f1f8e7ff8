"""Pose terms built from native GTSAM factors: metric motion, pose loop closure, pose prior.

A motion model turns an action into the relative pose it predicts,
``g(x_t, a_t) = x_t * delta(a_t)``, so Phi_mot is a ``BetweenFactorPose3``
on ``delta(a_t)``. The default, `odometry_motion`, reads the action as the
measured relative pose itself (a ``gtsam.Pose3``, a 4x4 matrix or a twist).
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_key
from jlaw_gtsam.factors.noise import check_noise_model, maybe_robust

MotionModel = Callable[[object], gtsam.Pose3]


def as_pose3(value, what="pose") -> gtsam.Pose3:
    """A gtsam.Pose3 from a Pose3, a 4x4 homogeneous matrix, or a 6-vector twist [omega, v]."""
    if isinstance(value, gtsam.Pose3):
        return value
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise JlawError(f"{what} contains NaN or Inf")
    if arr.shape == (6,):
        return gtsam.Pose3.Expmap(arr)
    if arr.shape == (4, 4):
        R = arr[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
            raise JlawError(f"{what}: rotation block is not a rotation matrix")
        return gtsam.Pose3(arr)
    raise JlawError(f"{what} must be a gtsam.Pose3, a 4x4 matrix or a 6-vector twist, got shape {arr.shape}")


def odometry_motion(action) -> gtsam.Pose3:
    """Default motion model: the action is the measured relative pose (odometry)."""
    return as_pose3(action, "odometry action")


def _pose_model(sigmas, cauchy_scale, noise_model, what):
    if noise_model is not None:
        return check_noise_model(noise_model, 6, what)
    return maybe_robust(6, sigmas, cauchy_scale)


def motion_factor(
    key_a, key_b, action, sigmas=0.1, motion_model: MotionModel = odometry_motion, noise_model=None
) -> gtsam.BetweenFactorPose3:
    """Phi_mot: x_{t+1} boxminus g(x_t, a_t), as a BetweenFactorPose3. Sigmas are [rot(3), trans(3)]."""
    return gtsam.BetweenFactorPose3(
        check_key(key_a, "key_a"),
        check_key(key_b, "key_b"),
        as_pose3(motion_model(action), "motion model output"),
        _pose_model(sigmas, None, noise_model, "motion"),
    )


def pose_loop_factor(
    key_i, key_j, relative_pose, sigmas=0.1, cauchy_scale=None, noise_model=None
) -> gtsam.BetweenFactorPose3:
    """Phi_loop^X: a metric loop closure between two poses (identity for a return to the same place)."""
    return gtsam.BetweenFactorPose3(
        check_key(key_i, "key_i"),
        check_key(key_j, "key_j"),
        as_pose3(relative_pose, "loop relative pose"),
        _pose_model(sigmas, cauchy_scale, noise_model, "pose loop"),
    )


def pose_prior(key, pose, sigmas=1e-3, noise_model=None) -> gtsam.PriorFactorPose3:
    """Anchor a pose (gauge freedom of a pose graph)."""
    return gtsam.PriorFactorPose3(
        check_key(key, "key"), as_pose3(pose, "prior pose"), _pose_model(sigmas, None, noise_model, "pose prior")
    )
