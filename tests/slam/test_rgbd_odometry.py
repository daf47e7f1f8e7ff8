"""Depth odometry (`slam/rgbd_odometry.py`) on rendered pairs whose relative pose is known."""

from __future__ import annotations

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative, se3_exp, se3_log
from jlaw_gtsam.data.scenes import Intrinsics, RoomRenderer, make_room
from jlaw_gtsam.data.tum_download import kinect_depth
from jlaw_gtsam.slam.rgbd_odometry import FAILED_SIGMA, OdometryOptions, depth_odometry

W, H = 160, 120
#: the defaults, fitted to the image size by depth_odometry (160 x 120: levels 160, 80, 40 wide)
OPTS = OdometryOptions()


def _render(poses, t=1.0, f=4):
    room = make_room(0, 1, "shared-room")
    w, h = 640 // f, 480 // f
    intr = Intrinsics(w, h, 517.3 / f, 516.5 / f, (318.6 + 0.5) / f - 0.5, (255.3 + 0.5) / f - 0.5)
    with RoomRenderer(room, intr, supersample=1) as rr:
        depths = [rr.render(T, t)[1].astype(np.float32) for T in poses]
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
    return room, depths, K


def _pair(delta):
    room = make_room(0, 1, "shared-room")
    A = room.camera_pose(1.0)
    return [A, A @ delta]


def _stream(t0=1.0, n=4, f=2, seed=0):
    """Kinect-like depth images along the room's camera path at 30 Hz (320 x 240 by default)."""
    room = make_room(0, 1, "shared-room")
    t = t0 + np.arange(n) / 30.0
    poses = room.camera_poses(t)
    _, depths, K = _render(poses, f=f)
    rng = np.random.default_rng(seed)
    return t, poses, [kinect_depth(d, rng) for d in depths], K


def test_recovers_known_relative_poses_on_kinect_like_depth():
    t, poses, depths, K = _stream()
    odo = depth_odometry(lambda k: depths[k], t, K, OPTS)
    assert odo.ok.all() and not odo.skipped
    for k in range(len(t) - 1):
        truth = relative(poses[k], poses[k + 1])  # 35 mm and 0.7 deg a frame: the identity is that far off
        err = se3_log(relative(odo.relatives[k], truth))
        assert np.linalg.norm(err[3:]) < 0.25 * np.linalg.norm(truth[:3, 3]), (k, err)
        assert np.degrees(np.linalg.norm(err[:3])) < 0.3, (k, err)
        # the step's covariance is a proper one (symmetric positive definite, sigmas of millimetres)
        C = odo.covariances[k]
        assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
        assert np.sqrt(np.diag(C))[3:].max() < 0.01
    # composed poses follow the path (relative to the first frame)
    e = se3_log(relative(odo.poses[-1], relative(poses[0], poses[-1])))
    assert np.linalg.norm(e[3:]) < 0.25 * np.linalg.norm(relative(poses[0], poses[-1])[:3, 3])


def test_options_fit_the_image_size():
    assert OPTS.for_size(640, 480) == OPTS  # a TUM image: 320, 160, 80 wide
    small = OPTS.for_size(160, 120)
    assert (small.base, small.min_pairs) == (1, 150)


def test_unreadable_and_empty_frames_are_counted_skips_and_a_failure_is_reported():
    room = make_room(0, 1, "shared-room")
    t = 1.0 + np.arange(4) / 30.0
    _, depths, K = _render(room.camera_poses(t))

    def read(k):
        if k == 1:
            raise JlawError("depth/1.png: cannot read image (broken PNG)")
        if k == 2:
            return np.zeros_like(depths[2])
        return depths[k]

    odo = depth_odometry(read, t, K, OPTS)
    assert [k for k, _ in odo.skipped] == [1, 2]
    assert "broken PNG" in odo.skipped[0][1] and "too few valid depth pixels" in odo.skipped[1][1]
    assert list(odo.frames) == [0, 3] and len(odo.report()) == 2
    # a pair that cannot align (the second image sees something else entirely): failed, constant velocity
    far = se3_exp(np.array([0.0, 1.2, 0.0, 0.5, 0.0, 0.3]))
    _, d2, _ = _render([room.camera_pose(1.0), room.camera_pose(1.0) @ far])
    odo = depth_odometry(lambda k: d2[k], np.array([0.0, 1 / 30]), K, OPTS)
    assert odo.failed == 1 and "constant-velocity" in odo.report()[0]
    assert np.allclose(odo.relatives[0], np.eye(4))  # no earlier step: the prediction is the identity
    assert np.allclose(np.sqrt(np.diag(odo.covariances[0])), FAILED_SIGMA)
    with pytest.raises(JlawError, match="at least 2 usable depth images"):
        depth_odometry(lambda k: np.zeros((H, W), np.float32), np.array([0.0, 0.1]), K, OPTS)
