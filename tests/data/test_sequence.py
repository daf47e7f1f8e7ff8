"""`jlaw_gtsam.data.sequence`: every rgb.txt frame, odometry joining consecutive frames, optional files, errors;
and TUM trajectories written and read back (by us and by evo)."""

from __future__ import annotations

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative, se3_exp
from jlaw_gtsam.data.sequence import Camera, is_sequence_dir, load_sequence, read_camera
from jlaw_gtsam.data.tum import read_trajectory, write_relative_poses, write_trajectory


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = [np.eye(4)]
    for _ in range(n - 1):
        out.append(out[-1] @ se3_exp(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.1, 3)]))
    return np.stack(out)


def make_dir(root, n=6, gt_every=1, odometry=True):
    """A sequence directory with tiny PNG frames, odometry and (some) ground truth."""
    from PIL import Image

    root.mkdir()
    (root / "rgb").mkdir()
    stamps = 100.0 + np.arange(n) / 30.0
    P = _poses(n)
    lines = []
    for k, t in enumerate(stamps):
        Image.fromarray(np.full((4, 4, 3), 10 * k, np.uint8)).save(root / "rgb" / f"{t:.6f}.png")
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("# rgb\n" + "\n".join(lines) + "\n")
    if odometry:
        write_relative_poses(
            root / "odometry.txt", stamps[:-1], stamps[1:], [relative(P[k], P[k + 1]) for k in range(n - 1)]
        )
    keep = np.arange(0, n, gt_every)
    write_trajectory(root / "groundtruth.txt", stamps[keep] + 0.001, P[keep])
    return stamps, P


def test_every_frame_with_odometry_and_partial_groundtruth(tmp_path):
    stamps, P = make_dir(tmp_path / "s", n=7, gt_every=2)
    assert is_sequence_dir(tmp_path / "s") and not is_sequence_dir(tmp_path)
    s = load_sequence(tmp_path / "s")
    assert len(s) == 7 and np.allclose(s.timestamps, stamps) and s.name == "s"
    assert s.gt_mask.tolist() == [True, False, True, False, True, False, True]
    assert np.allclose(s.groundtruth[s.gt_mask], P[::2], atol=1e-8)
    assert np.allclose(s.odometry[2], relative(P[2], P[3]), atol=1e-8)
    assert s.frames(2).shape == (7, 2, 2, 3) and s.depth(0) is None and not s.has_depth


def test_optional_files_and_errors(tmp_path):
    make_dir(tmp_path / "a", odometry=False)
    s = load_sequence(tmp_path / "a", require_odometry=False)
    assert s.odometry is None
    with pytest.raises(JlawError, match="missing odometry"):
        load_sequence(tmp_path / "a")
    (tmp_path / "a" / "groundtruth.txt").unlink()
    assert load_sequence(tmp_path / "a", require_odometry=False).groundtruth is None
    with pytest.raises(JlawError, match="missing ground-truth"):
        load_sequence(tmp_path / "a", require_odometry=False, require_groundtruth=True)
    stamps, P = make_dir(tmp_path / "b", n=5)
    write_relative_poses(tmp_path / "b" / "odometry.txt", stamps[:-2], stamps[1:-1], [np.eye(4)] * 3)
    with pytest.raises(JlawError, match="3 relative poses for 5 frames"):
        load_sequence(tmp_path / "b")
    write_relative_poses(tmp_path / "b" / "odometry.txt", stamps[:-1] + 0.5, stamps[1:] + 0.5, [np.eye(4)] * 4)
    with pytest.raises(JlawError, match="not frames 0 and 1"):
        load_sequence(tmp_path / "b")


def test_intrinsics_file_and_scaling(tmp_path):
    (tmp_path / "intrinsics.txt").write_text("# fx fy cx cy w h\n50 50 31.5 31.5 64 64\n")
    cam, scale = read_camera(tmp_path)
    assert cam == Camera(50.0, 50.0, 31.5, 31.5, 64, 64) and scale == 5000.0
    half = cam.for_image(32, 32)
    assert half.fx == 25.0 and half.cx == pytest.approx(15.5)
    (tmp_path / "intrinsics.txt").write_text("50 50 31.5\n")
    with pytest.raises(JlawError, match="fx fy cx cy"):
        read_camera(tmp_path)
    (tmp_path / "intrinsics.txt").write_text("-5 50 31.5 31.5\n")
    with pytest.raises(JlawError, match="positive"):
        read_camera(tmp_path)


def test_trajectory_round_trip_and_evo_reads_it(tmp_path):
    stamps = 1_700_000_000.0 + np.arange(20) / 30.0
    P = _poses(20, seed=3)
    f = tmp_path / "t.txt"
    write_trajectory(f, stamps, P, header="round trip")
    t2, P2 = read_trajectory(f)
    assert np.abs(t2 - stamps).max() <= 5e-7  # 6 decimals, as TUM writes them
    assert np.abs(P2 - P).max() < 1e-8
    file_interface = pytest.importorskip("evo.tools.file_interface")
    traj = file_interface.read_tum_trajectory_file(str(f))
    assert np.allclose(traj.timestamps, stamps) and np.abs(np.stack(traj.poses_se3) - P).max() < 1e-8
    with pytest.raises(JlawError, match="strictly increasing"):
        write_trajectory(f, stamps[::-1], P)
