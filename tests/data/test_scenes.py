"""Stand-in scenes: rendering, determinism, depth, drifting odometry, revisits, the `jlaw scenes` command."""

import json
import math

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import dead_reckon as compose
from jlaw_gtsam.core.lie import relative, se3_log
from jlaw_gtsam.data.render import egl_available
from jlaw_gtsam.data.revisits import find_pose_revisits as find_revisits
from jlaw_gtsam.data.scenes import (
    MIN_CLEARANCE,
    Intrinsics,
    OdometryModel,
    generate_scene,
    load_scene,
    look_at,
    make_room,
    simulate_odometry,
    split_of,
)

EGL, WHY = egl_available()
needs_egl = pytest.mark.skipif(not EGL, reason=f"no headless OpenGL here: {WHY}")
FRAMES, SIZE = 40, 64


def _yaw(T):
    """Heading of the optical axis in the world's xy plane."""
    return math.atan2(T[1, 2], T[0, 2])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------- rendered scenes


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    if not EGL:
        pytest.skip(WHY)
    return generate_scene(tmp_path_factory.mktemp("scenes") / "s", seed=5, index=1, frames=FRAMES, size=SIZE)


@pytest.fixture(scope="module")
def scene(scene_dir):
    return load_scene(scene_dir)


@pytest.fixture(scope="module")
def room():
    return make_room(5, 1)


@pytest.fixture(scope="module")
def renderer(room):
    if not EGL:
        pytest.skip(WHY)
    with room.renderer(Intrinsics.for_size(SIZE)) as r:
        yield r


@needs_egl
def test_scene_directory_is_a_tum_sequence(scene, scene_dir):
    assert len(scene) == FRAMES and scene.sequence.dropped == 0 and scene.sequence.has_depth
    meta = json.loads((scene_dir / "scene.json").read_text())
    assert meta["seed"] == 5 and meta["index"] == 1 and meta["split"] == "train"
    assert meta["distractors"] == len(make_room(5, 1).distractors) >= 2
    assert meta["intrinsics"]["width"] == SIZE and scene.intrinsics == Intrinsics.for_size(SIZE)
    np.testing.assert_allclose(np.diff(scene.timestamps), 1 / 30, atol=2e-6)
    assert scene.odometry.shape == (FRAMES - 1, 4, 4)
    assert not list(scene_dir.parent.glob(".*"))  # the hidden work directory was renamed away


@needs_egl
def test_images_vary_and_consecutive_frames_are_similar(scene):
    imgs = np.stack([scene.sequence.rgb(k) for k in range(FRAMES)]).astype(float)
    assert imgs.shape == (FRAMES, SIZE, SIZE, 3)
    assert imgs.std(axis=(1, 2, 3)).min() > 20  # textured, not constant
    step = np.abs(imgs[1:] - imgs[:-1]).mean(axis=(1, 2, 3))
    far = np.abs(imgs[20:] - imgs[:-20]).mean(axis=(1, 2, 3))
    assert step.max() > 0 and step.mean() < 0.5 * far.mean()


@needs_egl
def test_distractors_move_under_a_static_camera(room, renderer):
    d0 = room.distractors[0].pose(0.0)[:3, 3]
    cam = look_at(room.camera_pose(0.0)[:3, 3], d0)
    a_rgb, a_depth = renderer.render(cam, 0.0)
    b_rgb, b_depth = renderer.render(cam, 1 / 30)
    moved = np.abs(a_rgb.astype(int) - b_rgb).sum(axis=2) > 0
    assert moved.any() and moved.mean() < 0.5  # a small part of the view changes between frames
    assert np.abs(a_depth - b_depth).max() > 0.01
    c_rgb, c_depth = renderer.render(cam, 0.0)  # same pose, same time: the identical frame
    np.testing.assert_array_equal(a_rgb, c_rgb)
    np.testing.assert_array_equal(a_depth, c_depth)
    # the static part of the room is untouched: pixels far from every distractor do not change
    later_rgb, _ = renderer.render(cam, 3.0)
    assert (np.abs(a_rgb.astype(int) - later_rgb).sum(axis=2) > 0).mean() > moved.mean()


@needs_egl
def test_same_seed_identical_pixels_other_seed_differs(scene, scene_dir, tmp_path):
    again = load_scene(generate_scene(tmp_path / "again", seed=5, index=1, frames=FRAMES, size=SIZE))
    for k in (0, 17, FRAMES - 1):
        np.testing.assert_array_equal(again.sequence.rgb(k), scene.sequence.rgb(k))
        np.testing.assert_array_equal(again.sequence.depth(k), scene.sequence.depth(k))
        assert again.sequence.rgb_files[k].read_bytes() == scene.sequence.rgb_files[k].read_bytes()
    np.testing.assert_array_equal(again.poses, scene.poses)
    np.testing.assert_array_equal(again.odometry, scene.odometry)
    other = load_scene(generate_scene(tmp_path / "other", seed=5, index=2, frames=2, size=SIZE))
    assert np.abs(other.sequence.rgb(0).astype(int) - scene.sequence.rgb(0)).mean() > 10


@needs_egl
def test_depth_back_projects_inside_the_room(scene, room):
    K = scene.intrinsics.K
    u, v = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
    rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    a, b, h = room.half[0], room.half[1], room.height
    on_surface = []
    for k in range(0, FRAMES, 13):
        d = scene.sequence.depth(k).ravel()
        assert d.min() > MIN_CLEARANCE * 0.5 and d.max() < math.sqrt((2 * a) ** 2 + (2 * b) ** 2 + h**2)
        T = scene.poses[k]
        pts = (T[:3, :3] @ (rays * d) + T[:3, 3:4]).T
        tol = 0.02
        assert (np.abs(pts[:, 0]) <= a + tol).all() and (np.abs(pts[:, 1]) <= b + tol).all()
        assert (pts[:, 2] >= -tol).all() and (pts[:, 2] <= h + tol).all()
        surf = (
            (np.abs(np.abs(pts[:, 0]) - a) < tol)
            | (np.abs(np.abs(pts[:, 1]) - b) < tol)
            | (np.abs(pts[:, 2]) < tol)
            | (np.abs(pts[:, 2] - h) < tol)
        )
        on_surface.append(surf.mean())
    assert min(on_surface) > 0.3  # walls, floor and ceiling fill much of every view


@needs_egl
def test_projection_puts_a_point_where_k_says(renderer, room):
    """A camera looking at a floor corner region: the depth of the pixel a floor point projects to is its z."""
    cam = look_at([0.0, 0.0, 1.4], [room.half[0] * 0.5, 0.0, 0.0])
    _, depth = renderer.render(cam, 0.0)
    K = Intrinsics.for_size(SIZE).K
    p_world = np.array([room.half[0] * 0.5, 0.1, 0.0])
    p_cam = cam[:3, :3].T @ (p_world - cam[:3, 3])
    u, v = (K @ p_cam)[:2] / p_cam[2]
    iu, iv = int(round(u)), int(round(v))
    assert 0 <= iu < SIZE and 0 <= iv < SIZE
    # a pixel centre at (iu, iv) sees the floor; depth there agrees with the ray-plane intersection
    ray = cam[:3, :3] @ np.linalg.inv(K) @ np.array([iu, iv, 1.0])
    z_expected = -cam[2, 3] / ray[2]  # camera-frame z of the floor hit (ray has unit z in camera frame)
    assert abs(depth[iv, iu] - z_expected) < 2e-3 * z_expected


@needs_egl
def test_stored_odometry_is_the_simulated_one(scene):
    rel_t = scene.timestamps - scene.timestamps[0]
    rng = np.random.default_rng(np.random.SeedSequence([5, 1, 1]))
    odo, biases = simulate_odometry(scene.poses, rel_t, OdometryModel(), rng)
    assert biases["yaw_bias"] == pytest.approx(scene.meta["odometry"]["yaw_bias"])
    np.testing.assert_allclose(scene.odometry, odo, atol=1e-6)
    err = np.linalg.norm(compose(scene.poses[0], scene.odometry)[:, :3, 3] - scene.poses[:, :3, 3], axis=1)
    assert 0 < err[-1] < 0.2  # drifting, but close over 1.3 s


def test_load_scene_errors(tmp_path):
    with pytest.raises(JlawError, match="scene.json: missing scene file"):
        load_scene(tmp_path)
    (tmp_path / "scene.json").write_text(
        '{"format": "other", "split": "train", "intrinsics": {}, "seed": 0, "index": 0}'
    )
    with pytest.raises(JlawError, match="field 'format' is 'other'"):
        load_scene(tmp_path)
    (tmp_path / "scene.json").write_text("{not json")
    with pytest.raises(JlawError, match="scene.json: not valid JSON"):
        load_scene(tmp_path)


# ---------------------------------------------------------------- trajectories, odometry, revisits (no rendering)


def test_rooms_depend_on_seed_only():
    a, b, c = make_room(0, 0), make_room(0, 0), make_room(0, 1)
    assert a.describe() == b.describe() and a.describe() != c.describe()
    assert make_room(1, 0).describe() != a.describe()
    t = np.arange(0, 20, 0.5)
    np.testing.assert_array_equal(a.camera_poses(t), b.camera_poses(t))
    assert [split_of(i, 8) for i in range(8)] == ["train"] * 4 + ["test"] * 4


def test_shared_room_layout_is_one_room_with_its_own_paths_distractors_and_light():
    rooms = [make_room(0, i) for i in range(8)]
    per = [make_room(0, i, "per-room") for i in range(8)]
    assert all(r.layout == "shared-room" for r in rooms) and per[3].layout == "per-room"
    fixed = ("size", "walls", "floor", "ceiling", "posters", "cabinets")
    for r in rooms[1:]:
        a, b = rooms[0].describe(), r.describe()
        assert {k: a[k] for k in fixed} == {k: b[k] for k in fixed}  # the same room
        assert a["camera"] != b["camera"] and a["light"] != b["light"]  # its own path and lighting
        assert (a["ambient"], a["diffuse"]) != (b["ambient"], b["diffuse"])
    assert len({json.dumps(r.describe()["distractors"]) for r in rooms}) == 8
    assert len({tuple(r.describe()["walls"][0]) + (r.half,) for r in per}) == 8  # per-room: 8 rooms
    # sequence 0 of both layouts is the same room with the same distractors (the per-room draws are the earlier ones)
    a, b = per[0].describe(), rooms[0].describe()
    assert {k: a[k] for k in fixed + ("distractors",)} == {k: b[k] for k in fixed + ("distractors",)}
    assert per[2].camera.ellipse == (0.62 * per[2].half[0], 0.62 * per[2].half[1])
    with pytest.raises(JlawError, match="layout must be one of"):
        make_room(0, 0, "one-room")


@pytest.mark.parametrize("layout", ["shared-room", "per-room"])
@pytest.mark.parametrize("index", range(8))
def test_camera_keeps_clear_and_is_rigid_and_smooth(index, layout):
    room = make_room(0, index, layout)
    t = np.arange(600) / 30
    P = room.camera_poses(t)
    assert min(room.clearance(P[k, :3, 3], t[k]) for k in range(0, 600, 3)) >= MIN_CLEARANCE
    R = P[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    steps = np.array([se3_log(relative(P[k], P[k + 1])) for k in range(599)])
    assert np.linalg.norm(steps[:, 3:], axis=1).max() < 0.08  # < 2.4 m/s
    assert np.linalg.norm(steps[:, :3], axis=1).max() < 0.06  # < 100 deg/s
    assert np.ptp(P[:, 2, 3]) > 0.2  # varying heights


def test_exact_odometry_composes_to_ground_truth():
    P = make_room(2, 3).camera_poses(np.arange(300) / 30)
    odo, _ = simulate_odometry(P, np.arange(300) / 30, OdometryModel.exact())
    np.testing.assert_allclose(compose(P[0], odo), P, atol=1e-8)


def test_yaw_bias_alone_turns_the_heading_by_bias_times_time():
    t = np.arange(600) / 30
    P = make_room(2, 3).camera_poses(t)
    odo, b = simulate_odometry(P, t, OdometryModel.exact(), yaw_bias=0.01, scale_bias=0.0)
    dead = compose(P[0], odo)
    yaw_err = _wrap(np.array([_yaw(dead[k]) - _yaw(P[k]) for k in range(600)]))
    assert yaw_err[-1] == pytest.approx(0.01 * t[-1], rel=0.05)
    odo, _ = simulate_odometry(P, t, OdometryModel.exact(), yaw_bias=0.0, scale_bias=0.05)
    # scale only: every step is 5 % longer, rotations exact
    for k in (0, 100, 598):
        true = relative(P[k], P[k + 1])
        np.testing.assert_allclose(odo[k][:3, :3], true[:3, :3], atol=1e-12)
        assert np.linalg.norm(odo[k][:3, 3]) == pytest.approx(1.05 * np.linalg.norm(true[:3, 3]), rel=1e-9)


def test_drifting_odometry_error_grows_with_time():
    t = np.arange(600) / 30
    P = make_room(0, 4).camera_poses(t)
    growth = []
    for seed in range(3):
        odo, b = simulate_odometry(P, t, OdometryModel(), seed)
        assert 0.003 <= abs(b["yaw_bias"]) <= 0.008 and 0.01 <= abs(b["scale_bias"]) <= 0.03
        err = np.linalg.norm(compose(P[0], odo)[:, :3, 3] - P[:, :3, 3], axis=1)
        assert err[-100:].mean() > 3 * err[:100].mean() and err[-1] > 0.1
        rot = [np.linalg.norm(se3_log(relative(P[k], compose(P[0], odo)[k]))[:3]) for k in (50, 599)]
        assert rot[1] > rot[0]
        growth.append(err[-1])
    assert len(set(np.round(growth, 6))) == 3  # the noise differs by seed


def test_revisits_in_a_generated_trajectory():
    t = np.arange(600) / 30
    room = make_room(0, 0)
    P = room.camera_poses(t)
    pairs = find_revisits(P, max_distance=0.3, max_angle_deg=20.0, min_gap=90)
    assert len(pairs) >= 20
    lap = room.camera.lap_seconds * 30
    for i, j in pairs:
        assert j - i >= 90
        assert np.linalg.norm(P[i, :3, 3] - P[j, :3, 3]) <= 0.3
        assert math.degrees(math.acos(np.clip(P[i, :3, 2] @ P[j, :3, 2], -1, 1))) <= 20.0
        assert 0.6 * lap < j - i < 1.4 * lap  # a lap later, not the next step
    # with a time gap in seconds instead of frames
    assert find_revisits(P, timestamps=t, min_gap_seconds=3.0) == pairs
    for index in range(1, 8):
        assert len(find_revisits(make_room(0, index).camera_poses(t))) >= 10


def test_revisit_finder_on_a_handmade_trajectory():
    # a circle flown twice; on the second lap the camera faces the other way for half the lap
    n = 100
    P = []
    for k in range(2 * n):
        th = 2 * np.pi * k / n
        pos = np.array([2 * math.cos(th), 2 * math.sin(th), 1.0])
        target = pos + np.array([-math.sin(th), math.cos(th), 0.0]) * (1 if k < 1.5 * n else -1)
        P.append(look_at(pos, target))
    P = np.stack(P)
    pairs = find_revisits(P, max_distance=0.05, max_angle_deg=10.0, min_gap=10)
    assert pairs == [(j - n, j) for j in range(n, int(1.5 * n))]
    with pytest.raises(JlawError, match="min_gap_seconds needs one timestamp per pose"):
        find_revisits(P, min_gap_seconds=1.0)


# ---------------------------------------------------------------- errors and the command line


def test_egl_missing_is_a_clear_error(monkeypatch):
    moderngl = pytest.importorskip("moderngl")

    from jlaw_gtsam.data import render

    def fail(**kw):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    with pytest.raises(JlawError, match="headless rendering needs OpenGL 3.3 through EGL.*eglGetDisplay failed"):
        render.create_context()


def test_generate_scene_argument_errors(tmp_path):
    with pytest.raises(JlawError, match="does not exist"):
        generate_scene(tmp_path / "a" / "b", seed=0)
    (tmp_path / "here").mkdir()
    with pytest.raises(JlawError, match="already exists"):
        generate_scene(tmp_path / "here", seed=0)
    with pytest.raises(JlawError, match="at least 2 frames"):
        generate_scene(tmp_path / "x", seed=0, frames=1)


@needs_egl
def test_cli_generate_keep_conflict_and_info(tmp_path, capsys):
    from jlaw_gtsam.cli import main

    out = tmp_path / "set"
    args = ["scenes", "generate", "-o", str(out), "--frames", "4", "--size", "16", "--scenes", "2", "--quiet"]
    assert main(args) == 0
    index = json.loads((out / "index.json").read_text())
    assert [s["split"] for s in index["scenes"]] == ["train", "test"]
    assert index["layout"] == "shared-room"  # the default
    assert json.loads((out / "scene_01" / "scene.json").read_text())["room"]["layout"] == "shared-room"
    first = (out / "scene_01" / "rgb.txt").stat().st_mtime_ns
    assert main(args) == 0  # same parameters: kept, not re-rendered
    assert (out / "scene_01" / "rgb.txt").stat().st_mtime_ns == first
    assert main(args[:5] + ["5"] + args[6:]) == 2
    assert "exists with other parameters" in capsys.readouterr().err
    assert main(args[:5] + ["5"] + args[6:] + ["--overwrite"]) == 0
    assert len(load_scene(out / "scene_00")) == 5
    assert main(["scenes", "generate", "-o", str(out), "--frames", "0"]) == 2
    assert "--frames must be positive" in capsys.readouterr().err
    assert main(args + ["--layout", "per-room"]) == 2  # another layout is another scene set
    assert "exists with other parameters" in capsys.readouterr().err
    per = tmp_path / "per"
    assert (
        main(
            [
                "scenes",
                "generate",
                "-o",
                str(per),
                "--frames",
                "4",
                "--size",
                "16",
                "--scenes",
                "2",
                "--quiet",
                "--layout",
                "per-room",
            ]
        )
        == 0
    )
    assert json.loads((per / "index.json").read_text())["layout"] == "per-room"
    capsys.readouterr()
    assert main(["scenes", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "scene_00" in text and "scene_01" in text and "test" in text


@needs_egl
@pytest.mark.parametrize("s", [2, 3])
def test_supersampling_is_a_box_filter_with_centre_depth(room, s):
    with room.renderer(Intrinsics.for_size(24), supersample=s) as rr:
        pose = room.camera_pose(1.0)
        rgb, depth = rr.render(pose, 1.0)
        fine = rr.renderer
        W = 24 * s
        rgba = np.frombuffer(fine.color.read(), np.uint8).reshape(W, W, 4)[:, :, :3].astype(float)
        z = np.frombuffer(fine.zbuf.read(), np.float32).reshape(W, W).astype(float)
    box = rgba.reshape(24, s, 24, s, 3).mean(axis=(1, 3))
    assert np.abs(box - rgb).max() <= 1.0
    if s % 2:
        np.testing.assert_array_equal(depth, z[s // 2 :: s, s // 2 :: s].astype(np.float32))
    else:
        c = z.reshape(24, s, 24, s)[:, s // 2 - 1 : s // 2 + 1][:, :, :, s // 2 - 1 : s // 2 + 1]
        np.testing.assert_allclose(depth, 1 / (1 / c).mean(axis=(1, 3)), rtol=1e-5)
