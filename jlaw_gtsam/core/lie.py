"""SE(3) in GTSAM's convention, for torch.

GTSAM retracts a Pose3 with the full exponential on the right,
``X.retract(xi) == X * Expmap(xi)``, tangent order ``xi = [omega, v]``
(rotation first). The first-order change of a pose matrix ``T`` along tangent
direction ``e_i`` is therefore ``T @ G_i`` with ``G_i`` the se(3) generator,
which is all a learned factor needs to hand GTSAM exact pose Jacobians.
"""

from __future__ import annotations

import numpy as np
import torch


def se3_generators(dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """(6, 4, 4) generators of se(3) in GTSAM order [omega_x, omega_y, omega_z, v_x, v_y, v_z]."""
    g = torch.zeros(6, 4, 4, dtype=dtype, device=device)
    # hat(omega): skew-symmetric rotation part
    g[0, 1, 2], g[0, 2, 1] = -1.0, 1.0
    g[1, 0, 2], g[1, 2, 0] = 1.0, -1.0
    g[2, 0, 1], g[2, 1, 0] = -1.0, 1.0
    # translation part
    g[3, 0, 3] = 1.0
    g[4, 1, 3] = 1.0
    g[5, 2, 3] = 1.0
    return g


def tangent_directions(T: torch.Tensor) -> torch.Tensor:
    """d/dxi (T @ Exp(xi)) at xi = 0, as (6, B, 4, 4) matrices, for T of shape (B, 4, 4)."""
    g = se3_generators(T.dtype, T.device)
    return torch.einsum("bij,kjl->kbil", T, g)


def hat(xi: np.ndarray) -> np.ndarray:
    """4x4 matrix of a twist xi = [omega, v] (numpy, for tests and tools)."""
    w, v = xi[:3], xi[3:]
    m = np.zeros((4, 4))
    m[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    m[:3, 3] = v
    return m


def pose_matrices(poses) -> np.ndarray:
    """Stack gtsam.Pose3 objects into a (B, 4, 4) float64 array."""
    return np.stack([p.matrix() for p in poses]) if len(poses) else np.zeros((0, 4, 4))


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (numpy)."""
    theta = float(np.linalg.norm(w))
    K = hat(np.r_[w, 0, 0, 0])[:3, :3]
    if theta < 1e-10:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * K @ K


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 exponential of xi = [omega, v], equal to gtsam.Pose3.Expmap(xi).matrix()."""
    w, v = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    theta = float(np.linalg.norm(w))
    K = hat(np.r_[w, 0, 0, 0])[:3, :3]
    if theta < 1e-10:
        V = np.eye(3) + 0.5 * K
    else:
        V = np.eye(3) + (1 - np.cos(theta)) / theta**2 * K + (theta - np.sin(theta)) / theta**3 * K @ K
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = V @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Inverse of `se3_exp` for rotations below pi."""
    R, t = T[:3, :3], T[:3, 3]
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = float(np.arccos(cos))
    if theta < 1e-10:
        w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    else:
        w = theta / (2 * np.sin(theta)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    K = hat(np.r_[w, 0, 0, 0])[:3, :3]
    if theta < 1e-10:
        Vinv = np.eye(3) - 0.5 * K
    else:
        Vinv = np.eye(3) - 0.5 * K + (1 / theta**2) * (1 - theta * np.sin(theta) / (2 * (1 - np.cos(theta)))) * K @ K
    return np.r_[w, Vinv @ t]


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """T^-1 of one 4x4 rigid transform (R^T, -R^T t)."""
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM's Pose3 AdjointMap [[R, 0], [t^ R, R]] in the [omega, v] order."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = hat(np.r_[t, 0.0, 0.0, 0.0])[:3, :3] @ R
    return A


def relative(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """Ta^-1 Tb for 4x4 rigid transforms."""
    return rigid_inverse(Ta) @ Tb


def dead_reckon(start: np.ndarray, relatives: np.ndarray) -> np.ndarray:
    """(N+1, 4, 4) poses composed from a start pose and N relative poses (odometry integration)."""
    out = [np.asarray(start, float)]
    for R in np.asarray(relatives, float):
        out.append(out[-1] @ R)
    return np.stack(out)
