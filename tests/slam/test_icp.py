"""Point-to-plane ICP on depth images and the geometric verification of loop proposals."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative, se3_exp, se3_log
from jlaw_gtsam.slam.icp import icp
from jlaw_gtsam.slam.loop_closure import LoopVerifier, VerifyOptions

W = 48
K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (W - 1) / 2], [0, 0, 1]])


def box_depth(T: np.ndarray, half=(2.0, 2.5, 1.5), block=True) -> np.ndarray:
    """Depth image (z along the optical axis) of camera-to-world pose T inside an axis-aligned box room with a
    block on the floor (ray casting, numpy)."""
    v, u = np.mgrid[0:W, 0:W]
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((W, W))], -1)
    d = d_cam @ T[:3, :3].T
    o = T[:3, 3]
    best = np.full((W, W), np.inf)
    h = np.asarray(half)
    for ax in range(3):  # the room's six walls
        for sgn in (-1, 1):
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (sgn * h[ax] - o[ax]) / d[..., ax]
            best = np.where((s > 0) & (s < best), s, best)
    if block:  # a block 1 x 0.6 x 0.8 at (0.8, 1.2): geometry that fixes every direction
        lo, hi = np.array([0.3, 0.9, -1.5]), np.array([1.3, 1.5, -0.7])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tn = np.nanmax(np.minimum(t1, t2), -1)
        tf = np.nanmin(np.maximum(t1, t2), -1)
        hit = (tn <= tf) & (tn > 0)
        best = np.where(hit & (tn < best), tn, best)
    return best.astype(np.float32)  # s along d_cam, whose z is 1: s is the depth


def camera(x, y, yaw) -> np.ndarray:
    """Looking along +x rotated by yaw, horizontal (camera z forward, y down)."""
    R0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera axes in a world with z up
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ R0
    T[:3, 3] = [x, y, -0.2]
    return T


def test_icp_recovers_a_relative_pose_from_a_drifted_start():
    Ti, Tj = camera(-0.5, -0.3, 0.5), camera(-0.4, -0.2, 0.6)
    truth = relative(Ti, Tj)
    start = truth @ se3_exp(np.r_[0.02, -0.03, 0.02, 0.08, -0.05, 0.06])
    r = icp(box_depth(Ti), box_depth(Tj), K, start)
    assert r.converged and r.inlier_fraction > 0.3 and r.rms < 2e-3
    e = se3_log(relative(r.relative, truth))
    assert np.linalg.norm(e[3:]) < 1e-3 and np.linalg.norm(e[:3]) < 1e-3
    assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


def test_covariance_is_large_where_the_geometry_cannot_see_and_in_gtsams_tangent():
    # facing one flat wall: sliding along it (camera x, y) and turning about the optical axis are unobservable
    wall = np.full((W, W), 2.0, np.float32)
    r = icp(wall, wall, K, se3_exp(np.r_[0, 0, 0.01, 0.02, 0.01, 0.03]))
    sig = np.sqrt(np.diag(r.covariance))
    assert min(sig[2], sig[3], sig[4]) > 100 * max(sig[0], sig[1], sig[5])
    # the covariance is of eps in X_i^-1 X_j = T Exp(eps): a BetweenFactorPose3 with it is consistent with GTSAM
    Ti, Tj = camera(-0.5, -0.3, 0.5), camera(-0.45, -0.3, 0.55)
    r = icp(box_depth(Ti), box_depth(Tj), K, relative(Ti, Tj))
    f = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(r.relative), gtsam.noiseModel.Gaussian.Covariance(r.covariance))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(Ti))
    v.insert(2, gtsam.Pose3(Tj))
    assert f.error(v) < 1.0


def test_verifier_keeps_consistent_loops_and_rejects_wrong_ones():
    # frames 0..9 along x, then 10..19 back over the same places; odometry = truth (so the init is exact)
    P = np.stack([camera(-0.9 + 0.1 * k, -0.3, 0.4 + 0.02 * k) for k in range(10)])
    P = np.concatenate([P, P[::-1] @ se3_exp(np.r_[0, 0, 0, 0.01, 0.0, 0.01])])
    depths = [box_depth(T) for T in P] + [None]
    ver = LoopVerifier(K, lambda k: depths[k], P, VerifyOptions(window=5))
    first = ver.check(8, 11)
    second = ver.check(7, 12)
    assert first.stage == "consistency" and second.stage == "accepted"  # a loop needs an earlier one agreeing
    e = se3_log(relative(second.relative, relative(P[7], P[12])))
    assert np.linalg.norm(e[3:]) < 2e-3
    # a proposal between far places with a wrong start does not pass
    wrong = LoopVerifier(K, lambda k: depths[k], P @ se3_exp(np.r_[0, 0, 0.3, 0.4, 0, 0]))
    assert wrong.check(0, 19).stage in ("icp", "drift", "forward-backward", "consistency")
    with pytest.raises(JlawError, match="order of j"):
        ver.check(1, 5)
    assert ver.check(0, 20).stage == "no-depth"
