"""TUM RGB-D layout: parsing handwritten files, association, quaternions, validation, write -> load."""

import math

import numpy as np
import pytest
from PIL import Image

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import se3_exp, so3_exp
from jlaw_gtsam.data.tum import (
    TumWriter,
    associate,
    load_tum,
    pose_from_tum,
    pose_to_tum,
    quaternion_to_rotation,
    read_relative_poses,
    read_trajectory,
    rotation_to_quaternion,
    write_relative_poses,
    write_trajectory,
    write_tum,
)


def _png(path, value, size=(8, 6)):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size[1], size[0], 3), value, np.uint8)).save(path)


def _depth_png(path, metres, size=(8, 6)):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size[1], size[0]), round(metres * 5000), np.uint16)).save(path)


def _axis_angle_quaternion(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[math.sin(angle / 2) * axis, math.cos(angle / 2)]


@pytest.fixture
def handwritten(tmp_path):
    """A sequence written by hand in the TUM layout, with comments, a 100 Hz ground truth and frames to drop."""
    root = tmp_path / "seq"
    rgb_stamps = [10.000, 10.033, 10.067, 10.100, 10.133]
    for k, t in enumerate(rgb_stamps):
        _png(root / "rgb" / f"{t:.3f}.png", 40 * k)
    (root / "rgb" / "10.200.jpg").parent.mkdir(exist_ok=True)
    Image.fromarray(np.full((6, 8, 3), 99, np.uint8)).save(root / "rgb" / "10.200.jpg", quality=95)
    (root / "rgb.txt").write_text(
        "# color images\n# file: 'handwritten'\n# timestamp filename\n"
        + "".join(f"{t:.3f} rgb/{t:.3f}.png\n" for t in rgb_stamps)
        + "\n10.200\trgb/10.200.jpg\n"
    )
    depth_stamps = [10.002, 10.031, 10.070, 10.129, 10.203]  # no depth near 10.100: that frame is dropped
    for k, t in enumerate(depth_stamps):
        _depth_png(root / "depth" / f"{t:.3f}.png", 1.0 + k)
    (root / "depth.txt").write_text("# depth maps\n" + "".join(f"{t:.3f} depth/{t:.3f}.png\n" for t in depth_stamps))
    # ground truth every 10 ms from 10.000 to 10.150: 10.200 has none within 0.02 s
    gt = []
    for k in range(16):
        t = 10.0 + 0.01 * k
        q = _axis_angle_quaternion([0.0, 0.0, 1.0], 0.1 * k)
        gt.append(f"{t:.4f} {k * 0.1:.4f} {-k * 0.05:.4f} 1.5 {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (root / "groundtruth.txt").write_text(
        "# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt) + "\n"
    )
    return root


def test_handwritten_sequence_association_and_images(handwritten):
    seq = load_tum(handwritten)
    assert seq.has_depth and seq.rgb_count == 6
    np.testing.assert_allclose(seq.timestamps, [10.000, 10.033, 10.067, 10.133])
    assert seq.dropped == 2  # 10.100 has no depth, 10.200 no ground truth
    np.testing.assert_allclose(seq.pose_timestamps, [10.00, 10.03, 10.07, 10.13])
    np.testing.assert_allclose(seq.depth_timestamps, [10.002, 10.031, 10.070, 10.129])
    # the pose of 10.13 is GT line k = 13: translation (1.3, -0.65, 1.5), yaw 1.3 rad
    np.testing.assert_allclose(seq.poses[3][:3, 3], [1.3, -0.65, 1.5], atol=1e-9)
    np.testing.assert_allclose(seq.poses[3][:3, :3], so3_exp(np.array([0, 0, 1.3])), atol=1e-8)
    assert seq.rgb(2).shape == (6, 8, 3) and seq.rgb(2).dtype == np.uint8 and seq.rgb(2)[0, 0, 0] == 80
    assert seq.rgb(-1)[0, 0, 0] == 160
    np.testing.assert_allclose(seq.depth(1), 2.0)  # depth line 2 (10.031) holds 2 m
    small = seq.resized((4, 3))
    assert small.rgb(0).shape == (3, 4, 3) and small.depth(0).shape == (3, 4)
    with pytest.raises(IndexError):
        seq.rgb(4)
    stamps = [t for t, _, _ in seq.frames()]
    assert stamps == list(seq.timestamps)


def test_without_depth_and_jpg_frames(handwritten):
    seq = load_tum(handwritten, depth=False)
    assert not seq.has_depth and seq.dropped == 1  # only 10.200 (no GT within 0.02 s)
    seq = load_tum(handwritten, depth=False, max_difference=0.06)
    assert seq.dropped == 0 and seq.rgb(5)[0, 0, 0] in range(95, 104)  # the JPG frame, matched to GT 10.15
    with pytest.raises(JlawError, match="this sequence was loaded without depth"):
        seq.depth(0)


def test_associate_takes_closest_first_and_each_stamp_once():
    # TUM associate.py: 0.009 is closer to 0.010 than to 0.000, so frame 1 gets it and frame 0 none
    assert associate([0.000, 0.010], [0.009]) == [(1, 0)]
    assert associate([0.0, 1.0, 2.0], [0.015, 1.5, 1.99]) == [(0, 0), (2, 2)]
    assert associate([0.0, 1.0], [0.1, 1.1], max_difference=0.02, offset=-0.1) == [(0, 0), (1, 1)]
    assert associate([0.0], [0.02]) == []  # strictly closer than max_difference


@pytest.mark.parametrize(
    "axis,angle", [([1, 0, 0], 0.3), ([0.2, -0.5, 0.8], 2.0), ([0, 1, 0], math.pi - 1e-6), ([1, 1, 1], 1e-7)]
)
def test_quaternion_matches_axis_angle_and_gtsam(axis, angle):
    gtsam = pytest.importorskip("gtsam")
    q = _axis_angle_quaternion(axis, angle)
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    R = quaternion_to_rotation(q)
    np.testing.assert_allclose(R, so3_exp(angle * n), atol=1e-9)
    np.testing.assert_allclose(R, gtsam.Rot3.Quaternion(q[3], q[0], q[1], q[2]).matrix(), atol=1e-9)
    np.testing.assert_allclose(quaternion_to_rotation(3.7 * q), R, atol=1e-12)  # normalised first
    np.testing.assert_allclose(quaternion_to_rotation(-q), R, atol=1e-12)  # q and -q: one rotation
    back = rotation_to_quaternion(R)
    assert back[3] >= 0 and min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-7


def test_pose_round_trip_random():
    rng = np.random.default_rng(3)
    for _ in range(200):
        T = se3_exp(np.r_[rng.normal(0, 1.5, 3), rng.normal(0, 3, 3)])
        np.testing.assert_allclose(pose_from_tum(pose_to_tum(T)), T, atol=1e-12)
    with pytest.raises(JlawError, match="zero quaternion"):
        quaternion_to_rotation([0, 0, 0, 0])


def test_write_load_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    n = 7
    stamps = 1305031102.175304 + np.arange(n) / 30.0
    poses = np.stack([se3_exp(np.r_[rng.normal(0, 1, 3), rng.normal(0, 2, 3)]) for _ in range(n)])
    rgb = rng.integers(0, 256, (n, 10, 12, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 10.0, (n, 10, 12))
    depth[:, 0, 0] = 0.0
    root = write_tum(tmp_path / "out", stamps, poses, rgb, depth, header="round trip\ntwo lines")
    assert (root / "rgb.txt").read_text().startswith("# round trip\n# two lines\n")
    seq = load_tum(root)
    assert len(seq) == n and seq.dropped == 0
    np.testing.assert_allclose(seq.timestamps, stamps, atol=5e-7)
    np.testing.assert_allclose(seq.poses, poses, atol=2e-8)
    for k in range(n):
        np.testing.assert_array_equal(seq.rgb(k), rgb[k])
        np.testing.assert_allclose(seq.depth(k), depth[k], atol=0.5 / 5000 + 1e-6)
        assert seq.depth(k)[0, 0] == 0
    assert not list(root.rglob(".*.tmp"))  # no temporary files left
    with TumWriter(tmp_path / "threaded", depth=True, threads=2) as w:  # PNGs encoded in the background
        for k in range(n):
            w.add(stamps[k], poses[k], rgb[k], depth[k])
    threaded = load_tum(tmp_path / "threaded")
    for k in range(n):
        assert threaded.rgb_files[k].read_bytes() == seq.rgb_files[k].read_bytes()
        assert threaded.depth_files[k].read_bytes() == seq.depth_files[k].read_bytes()
    # trajectories and relative-pose files
    write_trajectory(tmp_path / "traj.txt", stamps, poses)
    ts, ps = read_trajectory(tmp_path / "traj.txt")
    np.testing.assert_allclose(ps, poses, atol=2e-8)
    rel = np.stack([np.linalg.inv(poses[k]) @ poses[k + 1] for k in range(n - 1)])
    write_relative_poses(tmp_path / "odo.txt", stamps[:-1], stamps[1:], rel)
    a, b, r = read_relative_poses(tmp_path / "odo.txt")
    np.testing.assert_allclose(a, stamps[:-1], atol=5e-7)
    np.testing.assert_allclose(b, stamps[1:], atol=5e-7)
    np.testing.assert_allclose(r, rel, atol=5e-8)


def test_writer_is_atomic_and_validates(tmp_path):
    T = np.eye(4)
    img = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(RuntimeError):
        with TumWriter(tmp_path / "broken") as w:
            w.add(1.0, T, img)
            raise RuntimeError("interrupted")
    assert not (tmp_path / "broken" / "rgb.txt").exists()  # an interrupted sequence is never listed
    w = TumWriter(tmp_path / "w")
    w.add(1.0, T, img)
    with pytest.raises(JlawError, match="must be finite and after"):
        w.add(1.0, T, img)
    bad = T.copy()
    bad[0, 0] = 2.0
    with pytest.raises(JlawError, match="not a rigid transform"):
        w.add(2.0, bad, img)
    with pytest.raises(JlawError, match=r"rgb must be \(H, W, 3\) uint8"):
        w.add(2.0, T, img.astype(float))
    with pytest.raises(JlawError, match="depth given"):
        w.add(2.0, T, img, np.ones((4, 4)))
    with pytest.raises(JlawError, match="no frames were added"):
        TumWriter(tmp_path / "empty").close()
    with pytest.raises(JlawError, match="does not exist"):
        TumWriter(tmp_path / "nope" / "seq")
    w.close()
    with pytest.raises(JlawError, match="already holds a sequence"):
        TumWriter(tmp_path / "w")
    TumWriter(tmp_path / "w", overwrite=True)
    wd = TumWriter(tmp_path / "d", depth=True)
    with pytest.raises(JlawError, match=r"depth must be finite, in \[0, 13.107\]"):
        wd.add(1.0, T, img, np.full((4, 4), 20.0))


# ---------------------------------------------------------------- each class of bad file


def _replace_line(path, number, text):
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


BAD_FILES = [
    # (which file, 1-based line to replace or None, new text, expected message fragments)
    (
        "groundtruth.txt",
        5,
        "10.0200 0.2 -0.1 1.5 0 0 0.0998",
        ["groundtruth.txt, line 5", "expected 8 fields", "found 7"],
    ),
    ("groundtruth.txt", 6, "10.0300 0.3 abc 1.5 0 0 0 1", ["groundtruth.txt, line 6", "ty 'abc' is not a number"]),
    ("groundtruth.txt", 7, "10.0400 0.4 -0.2 nan 0 0 0 1", ["groundtruth.txt, line 7", "tz is nan"]),
    ("groundtruth.txt", 8, "10.0400 0.5 -0.25 1.5 0 0 0 1", ["groundtruth.txt, line 8", "duplicate timestamp"]),
    ("groundtruth.txt", 9, "10.0100 0.5 -0.25 1.5 0 0 0 1", ["groundtruth.txt, line 9", "unsorted timestamp"]),
    ("groundtruth.txt", 4, "10.0100 0.1 -0.05 1.5 0 0 0 0", ["groundtruth.txt, line 4", "zero quaternion"]),
    ("rgb.txt", 5, "10.033 rgb/missing.png", ["rgb.txt, line 5", "image file rgb/missing.png does not exist"]),
    ("rgb.txt", 6, "10.067 rgb/10.067.png extra", ["rgb.txt, line 6", "expected 2 fields"]),
    ("rgb.txt", 4, "inf rgb/10.000.png", ["rgb.txt, line 4", "timestamp is inf"]),
    ("rgb.txt", 5, "10.033 rgb/notes.txt", ["rgb.txt, line 5", "not a PNG or JPG path"]),
    ("depth.txt", 3, "10.002 depth/10.031.png", ["depth.txt, line 3", "duplicate timestamp"]),
]


@pytest.mark.parametrize("name,line,text,expected", BAD_FILES, ids=[f"{b[0]}:{b[3][1]}" for b in BAD_FILES])
def test_bad_line_names_file_and_line(handwritten, name, line, text, expected):
    _replace_line(handwritten / name, line, text)
    with pytest.raises(JlawError) as exc:
        load_tum(handwritten)
    msg = str(exc.value)
    assert "\n" not in msg
    for fragment in expected:
        assert fragment in msg


@pytest.mark.parametrize("name", ["rgb.txt", "groundtruth.txt"])
def test_missing_list_file(handwritten, name):
    (handwritten / name).unlink()
    with pytest.raises(JlawError, match=f"{name}: missing"):
        load_tum(handwritten)


def test_missing_depth_when_required_and_missing_directory(handwritten, tmp_path):
    (handwritten / "depth.txt").unlink()
    assert not load_tum(handwritten).has_depth  # optional by default
    with pytest.raises(JlawError, match="depth.txt: missing depth list file"):
        load_tum(handwritten, depth=True)
    with pytest.raises(JlawError, match="sequence directory does not exist"):
        load_tum(tmp_path / "nowhere")


def test_empty_files_and_empty_association(handwritten):
    (handwritten / "groundtruth.txt").write_text("# nothing yet\n\n")
    with pytest.raises(JlawError, match=r"groundtruth.txt: no data lines \(empty sequence\)"):
        load_tum(handwritten)
    (handwritten / "groundtruth.txt").write_text("99.0 0 0 0 0 0 0 1\n")
    with pytest.raises(JlawError, match="no frame of rgb.txt, depth.txt and groundtruth.txt match within 0.02 s"):
        load_tum(handwritten)


def test_corrupt_image_is_reported_on_access(handwritten):
    (handwritten / "rgb" / "10.067.png").write_bytes(b"not a png")
    seq = load_tum(handwritten)  # existence is checked at load, contents when read
    with pytest.raises(JlawError, match=r"10.067.png: cannot read image"):
        seq.rgb(2)
    seq.rgb(1)


def test_byte_order_mark_and_crlf_are_read(handwritten):
    text = (handwritten / "rgb.txt").read_text()
    (handwritten / "rgb.txt").write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    assert len(load_tum(handwritten)) == 4


def test_non_utf8_list_file(handwritten):
    (handwritten / "rgb.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(JlawError, match="rgb.txt: not a text file"):
        load_tum(handwritten)


def test_relative_pose_file_errors(tmp_path):
    p = tmp_path / "odo.txt"
    p.write_text("1.0 2.0 0 0 0 0 0 0 1\n2.0 1.5 0 0 0 0 0 0 1\n")
    with pytest.raises(JlawError, match="odo.txt, line 2: t_to 1.5 is not after t_from"):
        read_relative_poses(p)
    p.write_text("1.0 2.0 0 0 0 0 0 0 0\n")
    with pytest.raises(JlawError, match="odo.txt, line 1: zero quaternion"):
        read_relative_poses(p)
