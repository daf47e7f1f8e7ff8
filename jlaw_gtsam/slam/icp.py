"""Point-to-plane ICP between two depth images: the metric relative pose of a proposed loop closure.

A learned place model proposes that frame j revisits frame i; this module
measures where j is relative to i from their depth images, as classical
RGB-D SLAM verifies loop candidates. Points of frame j (back-projected with
the pinhole intrinsics) are moved by the current estimate ``T`` (the pose of
camera j in camera i, ``T_i^-1 T_j``: what a ``BetweenFactorPose3(X_i, X_j)``
measures), projected into frame i and paired with the point stored at that
pixel (projective association, as KinectFusion does). Each Gauss-Newton step
minimises the Huber-weighted point-to-plane residuals ``n_q . (T p - q)`` over
a left perturbation ``T <- Exp(x) T``; pairs farther apart than a distance
gate (halved each iteration from ``max_distance`` down to ``min_distance``)
are dropped, which also drops most points on moving objects.

The result carries the Gauss-Newton covariance ``s^2 H^-1`` (``s^2`` the
weighted residual variance) mapped to GTSAM's tangent of the measurement
(``X_i^-1 X_j = T Exp(eps)``, ``eps = Ad(T^-1) x``), so a direction that the
geometry does not fix (a camera sliding along a flat wall) gets a large
sigma instead of a wrong, confident measurement. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import adjoint, rigid_inverse, se3_exp

#: sigma floor (rad, m) added to every measured covariance, and the largest sigma kept (a direction ICP
#: cannot see gets this much instead of an unbounded variance)
COVARIANCE_FLOOR = (1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)
MAX_SIGMA = 10.0
#: the pairing distance gate shrinks by this factor per iteration, from max_distance down to min_distance
GATE_DECAY = 0.7
#: the residual standard deviation assumed at least (m): perfect synthetic depth must not give zero covariance
RESIDUAL_FLOOR = 5e-4
#: converged when a Gauss-Newton step is shorter than this (rad and m together) at the final gate
CONVERGED_STEP = 2e-5


@dataclass
class IcpResult:
    relative: np.ndarray  # (4, 4) T_i^-1 T_j
    covariance: np.ndarray  # (6, 6) of eps in X_i^-1 X_j = relative * Exp(eps), [omega, v]
    inlier_fraction: float  # paired inliers / valid points of frame j
    rms: float  # point-to-plane residual RMS of the inliers [m]
    iterations: int
    converged: bool
    inliers: int

    def summary(self) -> str:
        return (
            f"ICP: {self.iterations} iterations ({'converged' if self.converged else 'not converged'}), "
            f"{self.inliers} inliers ({100 * self.inlier_fraction:.0f} %), rms {1000 * self.rms:.2f} mm"
        )


def vertex_map(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of a depth image in metres (z = depth; 0 where there is none)."""
    d = np.asarray(depth, float)
    if d.ndim != 2:
        raise JlawError(f"a depth image must be 2-D, got shape {d.shape}")
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]]
    return np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], axis=-1)


def normal_map(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals (H, W, 3), valid (H, W)) from central differences of a vertex map."""
    dx = np.zeros_like(V)
    dy = np.zeros_like(V)
    dx[:, 1:-1] = V[:, 2:] - V[:, :-2]
    dy[1:-1] = V[2:] - V[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    z = V[..., 2]
    valid = (norm > 1e-12) & (z > 0)
    valid[:, [0, -1]] = False
    valid[[0, -1], :] = False

    # a normal across a depth edge is meaningless: both neighbours must exist and be close in depth
    def close(a, b):
        return (a > 0) & (b > 0) & (np.abs(a - b) < 0.1 * np.maximum(a, b) + 0.02)

    ok_x = np.zeros_like(valid)
    ok_y = np.zeros_like(valid)
    ok_x[:, 1:-1] = close(z[:, 2:], z[:, :-2])
    ok_y[1:-1] = close(z[2:], z[:-2])
    valid &= ok_x & ok_y
    n = np.where(valid[..., None], n / np.maximum(norm, 1e-12)[..., None], 0.0)
    return n, valid


def projective_pairs(K: np.ndarray, ok: np.ndarray, points: np.ndarray, T: np.ndarray):
    """Projective data association: the points (P, 3) moved by ``T`` into the target camera, and the indices of
    those that land in front of it, inside its (H, W) image and on a valid target pixel, with that pixel's
    column and row. Returns (moved points (P, 3), idx, u, v)."""
    H, W = ok.shape[:2]
    p = points @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = np.round(K[0, 0] * p[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * p[:, 1] / zs + K[1, 2]).astype(np.int64)
    idx = np.nonzero(front & (u >= 0) & (u < W) & (v >= 0) & (v < H))[0]
    uu, vv = u[idx], v[idx]
    has = ok[vv, uu]
    return p, idx[has], uu[has], vv[has]


def icp(
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    K: np.ndarray,
    initial: np.ndarray,
    *,
    iterations: int = 30,
    max_distance: float = 0.3,
    min_distance: float = 0.03,
    stride: int = 1,
    min_points: int = 50,
) -> IcpResult:
    """The pose of camera j in camera i (``T_i^-1 T_j``) aligning depth image j onto depth image i.

    ``initial``: the starting estimate (e.g. the dead-reckoned relative pose);
    ``stride``: use every ``stride``-th pixel of frame j in each direction. Fewer
    than ``min_points`` pairs gives a result with ``converged=False`` and zero inliers.
    """
    K = np.asarray(K, float)
    T = np.array(initial, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise JlawError(f"ICP initial pose must be a finite 4x4 matrix, got shape {T.shape}")
    Vi = vertex_map(depth_i, K)
    Ni, ok_i = normal_map(Vi)
    dj = np.asarray(depth_j, float)[:: int(stride), :: int(stride)]
    Vj = vertex_map(np.asarray(depth_j, float), K)[:: int(stride), :: int(stride)][dj > 0]
    n_valid = max(1, len(Vj))
    failed = IcpResult(T, np.diag(np.full(6, MAX_SIGMA**2)), 0.0, float("inf"), 0, False, 0)
    converged = False
    it = 0
    for it in range(1, int(iterations) + 1):
        p, idx, uu, vv = projective_pairs(K, ok_i, Vj, T)
        ps, q, n = p[idx], Vi[vv, uu], Ni[vv, uu]
        gate = max(min_distance, max_distance * GATE_DECAY ** (it - 1))
        keep = np.linalg.norm(ps - q, axis=1) < gate
        ps, q, n = ps[keep], q[keep], n[keep]
        if len(ps) < min_points:
            failed.iterations = it
            return failed
        r = np.sum(n * (ps - q), axis=1)
        s = 1.4826 * np.median(np.abs(r)) + 1e-6
        w = np.minimum(1.0, 1.345 * s / np.maximum(np.abs(r), 1e-12))
        A = np.concatenate([np.cross(ps, n), n], axis=1)
        Aw = A * w[:, None]
        H = Aw.T @ A
        x = np.linalg.solve(H + 1e-9 * np.eye(6), -Aw.T @ r)
        T = se3_exp(x) @ T
        if np.linalg.norm(x) < CONVERGED_STEP and gate <= min_distance:
            converged = True
            break
    # covariance at the final estimate (left perturbation), then in the measurement's right tangent
    dof = max(1.0, float(w.sum()) - 6.0)
    s2 = max(float(np.sum(w * r**2) / dof), RESIDUAL_FLOOR**2)
    evals, evecs = np.linalg.eigh(H)
    seen = evals > 1e-9 * max(float(evals[-1]), 1e-300)  # directions the geometry constrains at all
    inv = np.where(seen, s2 / np.maximum(evals, 1e-300), MAX_SIGMA**2)
    cov_left = (evecs * inv) @ evecs.T
    Ad = adjoint(rigid_inverse(T))
    cov = Ad @ cov_left @ Ad.T
    cov = 0.5 * (cov + cov.T) + np.diag(np.square(COVARIANCE_FLOOR))
    ce, cv = np.linalg.eigh(cov)
    cov = (cv * np.minimum(ce, MAX_SIGMA**2)) @ cv.T
    return IcpResult(
        relative=T,
        covariance=cov,
        inlier_fraction=float(len(ps) / n_valid),
        rms=float(np.sqrt(np.mean(r**2))),
        iterations=it,
        converged=converged,
        inliers=int(len(ps)),
    )


__all__ = ["IcpResult", "icp", "vertex_map", "normal_map", "COVARIANCE_FLOOR", "MAX_SIGMA"]
