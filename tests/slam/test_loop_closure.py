"""Loop verification (`slam/loop_closure.py`) on rendered revisits whose relative pose is known, and the
geometric proposals (`slam/proposals.py`) against their closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative, se3_exp, se3_log
from jlaw_gtsam.data.scenes import Intrinsics, RoomRenderer, make_room
from jlaw_gtsam.data.sequence import Sequence
from jlaw_gtsam.data.tum_download import kinect_depth
from jlaw_gtsam.pipelines.sequence import depth_offsets
from jlaw_gtsam.slam.loop_closure import LoopVerifier, VerifyOptions, starts_around
from jlaw_gtsam.slam.proposals import GeometricProposals, path_lengths, union


def _render(poses, f, noise=True, t=4.0):
    """Depth images of the shared room at 640 / f x 480 / f with fr1 intrinsics scaled (Kinect-like noise,
    quantisation and holes when ``noise``), and their intrinsics."""
    room = make_room(0, 1, "shared-room")
    w, h = 640 // f, 480 // f
    intr = Intrinsics(w, h, 517.3 / f, 516.5 / f, (318.6 + 0.5) / f - 0.5, (255.3 + 0.5) / f - 0.5)
    with RoomRenderer(room, intr, supersample=1) as rr:
        depths = [rr.render(T, t)[1].astype(np.float32) for T in poses]
    rng = np.random.default_rng(0)
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1.0]])
    return [kinect_depth(d, rng).astype(np.float32) if noise else d for d in depths], K


def _revisit(f, drift, noise=True, t=4.0, excursion=True):
    """Frames 0, 1 (a first visit), then (``excursion``) 20 frames of a lap without depth, then two frames of a
    revisit near 0, 1; dead-reckoned poses = truth, but the revisit carried off by ``drift`` (the odometry's
    error after the lap, 9.4 m of path; a twist applied in the camera of the revisit's first frame)."""
    room = make_room(0, 1, "shared-room")
    A = room.camera_pose(t)
    step = se3_exp(np.r_[0.0, 0.01, 0.0, 0.03, 0.0, 0.0])
    back = se3_exp(np.r_[0.01, -0.04, 0.01, 0.08, -0.05, 0.1])  # the revisit: 14 cm and 2.4 deg from frame 0
    truth = np.stack([A, A @ step, A @ back, A @ back @ step])
    depths, K = _render(truth, f, noise, t)
    dr = truth.copy()
    E = truth[2] @ se3_exp(drift) @ np.linalg.inv(truth[2])
    dr[2:] = E @ truth[2:]
    if excursion:  # frames 2 .. 2 + n - 1 (no depth): a lap of a 1.5 m circle between the visits
        n = 20
        lap = np.tile(A, (n, 1, 1))
        ang = 2 * np.pi * (np.arange(n) + 1) / (n + 1)
        lap[:, 0, 3] += 1.5 * np.sin(ang)
        lap[:, 1, 3] += 1.5 * (1 - np.cos(ang))
        truth = np.concatenate([truth[:2], lap, truth[2:]])
        dr = np.concatenate([dr[:2], lap, dr[2:]])
        depths = depths[:2] + [None] * n + depths[2:]
    return truth, dr, depths, K


@pytest.mark.parametrize(
    "f, noise, drift, tol",
    [
        # a download's size (640 x 480) with Kinect-like depth, 19 cm off: the pyramid aligner, several starts
        (1, True, np.r_[0.005, -0.01, 0.005, 0.12, -0.08, 0.12], 0.008),
        # the stand-in scenes' size (64 x 48), clean depth, the few centimetres their odometry drifts: ICP
        (10, False, np.r_[0.002, 0.004, 0.0, 0.02, -0.015, 0.01], 0.002),
    ],
)
def test_a_rendered_revisit_is_verified_to_the_true_relative_pose(f, noise, drift, tol):
    truth, dr, depths, K = _revisit(f, drift, noise)
    a, b = len(dr) - 2, len(dr) - 1  # the revisit's frames
    start = relative(dr[0], dr[a])
    off0 = np.linalg.norm(se3_log(relative(relative(truth[0], truth[a]), start))[3:])
    assert off0 > 0.8 * np.linalg.norm(drift[3:])
    opts = VerifyOptions(window=30)
    assert opts.method_for(depths[0].shape[1]) == ("pyramid" if f == 1 else "icp")
    ver = LoopVerifier(K, lambda k: depths[k], dr, opts)
    first = ver.check(0, a)
    second = ver.check(1, b)
    assert first.stage == "consistency", first.stage  # no earlier loop to agree with
    assert second.stage == "accepted", second.stage
    for c in (first, second):
        e = se3_log(relative(c.relative, relative(truth[c.i], truth[c.j])))
        assert np.linalg.norm(e[3:]) < tol, (c.i, c.j, e)
        assert np.degrees(np.linalg.norm(e[:3])) < 0.3, (c.i, c.j, e)
    if f == 1:  # from the dead-reckoned start alone the same pair ends farther from the truth, or fails
        single = LoopVerifier(K, lambda k: depths[k], dr, VerifyOptions(window=30, start_offset=0.0)).check(0, a)
        e1 = np.linalg.norm(se3_log(relative(single.relative, relative(truth[0], truth[a])))[3:])
        assert single.stage == "icp" or e1 > tol


def test_a_correction_beyond_the_odometrys_drift_is_rejected():
    # the same 19 cm error, but no lap between the visits: 0.2 m of path cannot drift that much (5 cm + 5 %)
    truth, dr, depths, K = _revisit(10, np.r_[0.0, 0.0, 0.0, 0.12, -0.08, 0.12], noise=False, excursion=False)
    ver = LoopVerifier(K, lambda k: depths[k], truth, VerifyOptions(window=5))  # exact odometry: passes
    assert [ver.check(0, 2).stage, ver.check(1, 3).stage] == ["consistency", "accepted"]
    ver = LoopVerifier(K, lambda k: depths[k], dr, VerifyOptions(window=5, method="pyramid"))
    c = ver.check(0, 2)
    moved = np.linalg.norm((np.linalg.inv(relative(dr[0], dr[2])) @ c.relative)[:3, 3])
    assert c.stage == "drift" or (c.stage == "icp" and moved > 0.06), (c.stage, moved)


def test_a_pair_of_different_places_is_rejected():
    room = make_room(0, 1, "shared-room")
    A = room.camera_pose(4.0)
    # frames 2, 3 look the other way (180 degrees about the vertical), but the odometry says they revisit 0, 1
    turn = np.eye(4)
    turn[:3, :3] = se3_exp(np.r_[0.0, math.pi, 0.0, 0, 0, 0])[:3, :3]
    step = se3_exp(np.r_[0.0, 0.01, 0.0, 0.03, 0.0, 0.0])
    truth = np.stack([A, A @ step, A @ turn, A @ turn @ step])
    depths, K = _render(truth, 4)
    dr = np.stack(
        [A, A @ step, A @ se3_exp(np.r_[0, 0, 0, 0.05, 0, 0]), A @ step @ se3_exp(np.r_[0, 0, 0, 0.05, 0, 0])]
    )
    ver = LoopVerifier(K, lambda k: depths[k], dr, VerifyOptions(window=5))
    stages = [ver.check(0, 2).stage, ver.check(1, 3).stage]
    assert "accepted" not in stages, stages


def test_depth_on_another_clock_is_corrected_and_order_is_enforced():
    truth, dr, depths, K = _revisit(1, np.r_[0.0, 0.0, 0.0, 0.03, 0.0, 0.0], excursion=False)
    # the depth images were taken at the true poses; the RGB frames 20 ms earlier along a 1 m/s motion
    stamps = np.array([0.0, 1 / 30, 10.0, 10.0 + 1 / 30])
    v = se3_exp(np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.02])  # 2 cm forward in 20 ms
    rgb_dr = dr @ np.linalg.inv(v)
    off = depth_offsets(stamps, rgb_dr, stamps + 0.02)
    # the offsets come from the odometry of frames k-1, k only (constant velocity past frame k): 20 ms of the
    # 1/30 s step 0 -> 1 in the world frame; frame 0 has no earlier frame and uses the step to frame 1
    p = rgb_dr[:, :3, 3]
    assert np.allclose((rgb_dr[1] @ off[1])[:3, 3] - p[1], 0.6 * (p[1] - p[0]), atol=1e-9)
    assert np.allclose((rgb_dr[0] @ off[0])[:3, 3] - p[0], 0.6 * (p[1] - p[0]), atol=1e-9)
    assert np.allclose(depth_offsets(stamps, rgb_dr, stamps), np.eye(4))  # same clock: identity
    ver = LoopVerifier(K, lambda k: depths[k], rgb_dr, VerifyOptions(window=5), depth_offsets=off)
    ver.check(0, 2)
    c = ver.check(1, 3)
    # the result is between the RGB frames' poses: the true depth relative moved back by the offsets
    want = off[1] @ relative(truth[1], truth[3]) @ np.linalg.inv(off[3])
    assert c.stage == "accepted" and np.linalg.norm(se3_log(relative(c.relative, want))[3:]) < 0.005
    with pytest.raises(JlawError, match="order of j"):
        ver.check(0, 1)


def test_starts_cover_the_translation_axes():
    g = se3_exp(np.r_[0.1, 0.2, 0.3, 1.0, 2.0, 3.0])
    S = starts_around(g, 0.1)
    assert len(S) == 13 and np.allclose(S[0], g)
    assert all(np.allclose(T[:3, :3], g[:3, :3]) for T in S)
    shifts = sorted(tuple(np.round((T[:3, 3] - g[:3, 3]) / 0.1, 6)) for T in S[1:])
    want = sorted(tuple(s * np.eye(3)[ax]) for s in (-2.0, -1.0, 1.0, 2.0) for ax in range(3))
    assert shifts == want
    with pytest.raises(JlawError, match="method"):
        VerifyOptions(method="nope")


# ---------------------------------------------------------------- geometric proposals


def _line_and_back(n=100, step=0.05, offset=0.35):
    """Out along x for n frames, then back n frames on a parallel line ``offset`` metres away, same heading."""
    P = np.tile(np.eye(4), (2 * n, 1, 1))
    P[:n, 0, 3] = step * np.arange(n)
    P[n:, 0, 3] = step * np.arange(n)[::-1]
    P[n:, 1, 3] = offset
    return P


def test_geometric_radius_grows_with_the_path_length():
    g = GeometricProposals(min_gap=10, stride=1, radius=0.2, drift=0.02, max_radius=0.6, skip=0)
    assert np.allclose(g.radius_at([0.0, 5.0, 100.0]), [0.2, 0.3, 0.6])
    P = _line_and_back()
    c = path_lengths(P)
    assert np.isclose(c[-1], 0.05 * 99 * 2 + 0.35) and np.isclose(
        c[150] - c[40], 0.05 * 99 + 0.35 + 0.05 * 50 - 0.05 * 40
    )
    # closed form: frame i is a candidate of j iff |p_i - p_j| <= min(0.6, 0.2 + 0.02 (c_j - c_i)) (same heading)
    for j in (105, 130, 160, 199):
        d = np.linalg.norm(P[: j - 9, :3, 3] - P[j, :3, 3], axis=1)
        r = np.minimum(0.6, 0.2 + 0.02 * (c[j] - c[: j - 9]))
        want = set(np.nonzero(d <= r)[0].tolist())
        got = g.propose_at(P, j)
        if not want:
            assert got == []
            continue
        ((i, jj, p),) = got
        assert jj == j and math.isnan(p) and i in want
        score = {k: d[k] / r[k] for k in want}
        assert score[i] == min(score.values())
    # the 0.35 m offset is beyond the radius near the turn (short path) and within it far from the turn
    assert g.propose_at(P, 101) == []  # frame 98 is 0.35 m away after 0.5 m of path: radius 0.21
    ((i, _, _),) = g.propose_at(P, 199)  # frame 0, 0.35 m away after 10.3 m of path: radius 0.406
    assert i == 0
    # the viewing-direction gate: turn the second half around and nothing is proposed
    Q = P.copy()
    Q[100:, :3, :3] = se3_exp(np.r_[math.pi, 0.0, 0.0, 0, 0, 0])[:3, :3]  # optical axis reversed
    assert g.propose(Q) == []


def test_stride_min_gap_hops_and_the_union():
    g = GeometricProposals(min_gap=20, stride=5, radius=0.5, drift=0.0, max_radius=0.5, skip=15)
    P = _line_and_back(n=30, offset=0.1)
    props = g.propose(P)
    assert all(j % 5 == 0 for _, j, _ in props)
    hops = [(i, j) for i, j, _ in props if j - i == 15]
    assert hops == [(j - 15, j) for j in range(15, 60, 5)]
    revisits = [(i, j) for i, j, _ in props if j - i != 15]
    assert revisits and all(j - i >= 20 for i, j in revisits)
    assert [j for _, j, _ in props] == sorted(j for _, j, _ in props)
    merged, src = union([(3, 40, 0.9), (1, 50, 0.7)], [(3, 40, math.nan), (5, 45, math.nan)])
    assert [(i, j) for i, j, _ in merged] == [(3, 40), (5, 45), (1, 50)]
    assert src == ["both", "geometric", "place"] and merged[0][2] == 0.9 and math.isnan(merged[1][2])
    with pytest.raises(JlawError, match="skip"):
        GeometricProposals(min_gap=10, skip=10)


def test_nearest_depth_is_not_one_to_one_and_keeps_its_stamp(tmp_path):
    from pathlib import Path

    t = np.array([0.0, 0.033, 0.066, 0.1])
    files = [Path(f"d{k}.png") for k in range(3)]
    seq = Sequence(
        root=tmp_path, timestamps=t, rgb_files=[Path("x")] * 4, odometry=None, groundtruth=None, gt_mask=None,
        depth_files=None, camera=None, depth_stream_stamps=np.array([0.01, 0.045, 0.2]), depth_stream_files=files,
    )  # fmt: skip
    got, st = seq.nearest_depth(0.04)
    assert got == [files[0], files[1], files[1], None]  # 0.045 is the nearest of both 0.033 and 0.066
    assert np.allclose(st[:3], [0.01, 0.045, 0.045]) and np.isnan(st[3])
    seq.depth_stream_files = [None, files[1], files[2]]  # an image the odometry skipped is not offered
    got, _ = seq.nearest_depth(0.04)
    assert got == [None, files[1], files[1], None]  # frame 0: the next one, 0.045 s away, is beyond 0.04
