"""Every camera value is validated where it enters (`jlaw_gtsam.data.calibration`): scene.json and
intrinsics.txt through the same checks, depth scales, depth images by dtype and size, quaternions without
overflow. Each property is checked against an independent statement of the rule, never against the code's
own output."""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sequences import shared_data  # noqa: E402

from jlaw_gtsam.core.errors import JlawError  # noqa: E402
from jlaw_gtsam.data.calibration import depth_camera  # noqa: E402
from jlaw_gtsam.data.sequence import load_sequence, read_camera  # noqa: E402
from jlaw_gtsam.data.tum import quaternion_to_rotation, read_depth, read_relative_poses  # noqa: E402

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

finite = st.floats(-1e4, 1e4, allow_nan=False)
value = st.one_of(
    finite,
    st.integers(-100, 1000),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e308]),
    st.none(),
    st.booleans(),
    st.text(max_size=4),
    st.lists(st.integers(), max_size=2),
)


def _valid(d: dict) -> bool:
    """The rule of docs/sequences.md, written out independently of the implementation."""

    def num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if not all(k in d and num(d[k]) for k in ("fx", "fy", "cx", "cy")):
        return False
    if d["fx"] <= 0 or d["fy"] <= 0:
        return False
    w, h = d.get("width", 0), d.get("height", 0)
    if not (num(w) and num(h) and w == int(w) and h == int(h) and w >= 0 and h >= 0):
        return False
    if (w == 0) != (h == 0):
        return False
    return w == 0 or (0 <= d["cx"] <= w and 0 <= d["cy"] <= h)


@st.composite
def intrinsics(draw):
    d = {}
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if draw(st.integers(0, 9)) == 0 and k in ("width", "height"):
            continue  # sometimes absent
        d[k] = draw(st.one_of(value, st.floats(1, 500), st.integers(1, 640))) if draw(st.booleans()) else draw(value)
    if draw(st.booleans()):  # often a plausible camera, so that the accepting branch is exercised too
        d.update(fx=draw(st.floats(1, 500)), fy=draw(st.floats(1, 500)), width=64, height=48)
        d.update(cx=draw(st.floats(-10, 80)), cy=draw(st.floats(-10, 60)))
    return d


@SETTINGS
@given(d=intrinsics())
def test_scene_json_intrinsics_are_accepted_exactly_when_valid(tmp_path, d):
    (tmp_path / "scene.json").write_text(json.dumps({"intrinsics": d}))
    if _valid(d):
        cam, _ = read_camera(tmp_path)
        assert (cam.fx, cam.fy, cam.cx, cam.cy) == (d["fx"], d["fy"], d["cx"], d["cy"])
        assert (cam.width, cam.height) == (int(d.get("width", 0)), int(d.get("height", 0)))
    else:
        with pytest.raises(JlawError, match="scene.json: intrinsics"):
            read_camera(tmp_path)


@SETTINGS
@given(d=intrinsics())
def test_intrinsics_txt_goes_through_the_same_checks(tmp_path, d):
    """The same values as text: accepted exactly when scene.json would accept them (numbers written as text)."""
    keys = ["fx", "fy", "cx", "cy"] + (["width", "height"] if "width" in d and "height" in d else [])
    if not all(isinstance(d.get(k), (int, float)) and not isinstance(d.get(k), bool) for k in keys):
        return  # text cannot say "null" or "a string" the JSON way; those are covered above
    (tmp_path / "scene.json").unlink(missing_ok=True)
    (tmp_path / "intrinsics.txt").write_text(" ".join(repr(float(d[k])) for k in keys) + "\n")
    if _valid({k: d[k] for k in keys}):
        cam, _ = read_camera(tmp_path)
        assert math.isclose(cam.fx, d["fx"]) and math.isclose(cam.cy, d["cy"], abs_tol=1e-12)
    else:
        with pytest.raises(JlawError, match="intrinsics.txt"):
            read_camera(tmp_path)


@pytest.mark.parametrize(
    "meta, needle",
    [
        ({"depth_scale": "abc"}, "depth_scale must be a number"),
        ({"depth_scale": None}, "depth_scale must be a number"),
        ({"depth_scale": True}, "depth_scale must be a number"),
        ({"depth_scale": "5000"}, "depth_scale must be a number"),
        ({"depth_scale": 0}, "must be positive"),
        ({"depth_scale": -5000}, "must be positive"),
        ({"depth_scale": float("nan")}, "must be finite"),
        ({"depth_scale": [5000]}, "must be a number"),
        ({"intrinsics": [50, 50, 32, 24]}, "must be an object"),
        ({"intrinsics": "fx=50"}, "must be an object"),
        ({"intrinsics": {"fx": -50, "fy": 50, "cx": 32, "cy": 24}}, "must be positive"),
        ({"intrinsics": {"fx": 50, "fy": 50, "cx": 32, "cy": 24, "width": -64, "height": 48}}, "non-negative integer"),
        ({"intrinsics": {"fx": 50, "fy": 50, "cx": 32, "cy": 24, "width": 64.5, "height": 48}}, "integer"),
        ({"intrinsics": {"fx": 50, "fy": 50, "cx": 32, "cy": 24, "width": 64}}, "both width and height"),
        ({"intrinsics": {"fx": 50, "fy": 50, "cx": 320, "cy": 24, "width": 64, "height": 48}}, "outside"),
        ({"intrinsics": {"fx": 50, "fy": 50, "cx": 32}}, "missing cy"),
        ([1, 2, 3], "expected a JSON object"),
    ],
)
def test_bad_scene_json_values_are_one_clear_error(tmp_path, meta, needle):
    (tmp_path / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(JlawError, match=needle):
        read_camera(tmp_path)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_data(tmp_path_factory)


def test_scene_json_depth_scale_reaches_smooth_as_one_line(root, tmp_path, capsys):
    from jlaw_gtsam.cli import main

    seq = tmp_path / "seq"
    shutil.copytree(root / "s0", seq)
    for bad in ("abc", None):
        (seq / "scene.json").write_text(json.dumps({"depth_scale": bad}))
        assert main(["smooth", str(seq), "--checkpoint", str(root / "ckpt"), "-o", str(tmp_path / "o.h5")]) == 2
        err = capsys.readouterr().err
        assert "depth_scale must be a number" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o.h5").exists()


# ---------------------------------------------------------------- depth images


@SETTINGS
@given(
    kind=st.sampled_from(["uint16", "uint8", "float32"]),
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    scale=st.sampled_from([1000.0, 5000.0, 65535.0]),
    seed=st.integers(0, 2**16),
)
def test_depth_images_are_read_by_their_dtype(tmp_path, kind, shape, scale, seed):
    rng = np.random.default_rng(seed)
    if kind == "float32":
        a = rng.uniform(0, 10, shape).astype(np.float32)
        path = tmp_path / "d.tiff"
    else:
        a = rng.integers(0, np.iinfo(kind).max, shape, endpoint=True).astype(kind)
        path = tmp_path / "d.png"
    Image.fromarray(a).save(path)
    if kind == "uint8":  # 256 times too small if scaled as 16-bit: refused
        with pytest.raises(JlawError, match="8-bit depth image"):
            read_depth(path, scale)
        return
    m = read_depth(path, scale)
    expect = a.astype(np.float64) if kind == "float32" else a.astype(np.float64) / scale
    assert m.shape == shape and np.allclose(m, expect, rtol=1e-6, atol=0)


def test_float_depth_nan_is_no_reading_and_negative_is_refused(tmp_path):
    a = np.array([[1.5, np.nan], [np.inf, 0.0]], np.float32)
    Image.fromarray(a).save(tmp_path / "d.tiff")
    assert read_depth(tmp_path / "d.tiff").tolist() == [[1.5, 0.0], [0.0, 0.0]]
    Image.fromarray(np.array([[-1.0]], np.float32)).save(tmp_path / "n.tiff")
    with pytest.raises(JlawError, match="negative"):
        read_depth(tmp_path / "n.tiff")


def test_depth_frames_of_another_size_are_refused_before_the_camera_is_scaled(root, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(root / "s0", seq)
    s = load_sequence(seq)
    cam = depth_camera(s)
    first = Image.open(s.depth_files[0])
    assert (cam.width, cam.height) == first.size
    odd = s.depth_files[7]
    with Image.open(odd) as img:
        img.resize((img.width // 2, img.height // 2), Image.Resampling.NEAREST).save(odd)
    with pytest.raises(JlawError, match="must have the same size"):
        depth_camera(load_sequence(seq))
    shutil.copy(root / "s0" / odd.relative_to(seq), odd)  # the same size again
    with Image.open(s.depth_files[9]) as img:  # but one 8-bit frame
        Image.fromarray((np.asarray(img) // 256).astype(np.uint8)).save(s.depth_files[9])
    with pytest.raises(JlawError, match="8-bit depth image"):
        depth_camera(load_sequence(seq))


# ---------------------------------------------------------------- quaternions


def _gtsam_rotation(x, y, z, w):
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return gtsam.Rot3.Quaternion(w / n, x / n, y / n, z / n).matrix()


@SETTINGS
@given(
    q=st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: max(map(abs, q)) > 1e-3),
    e=st.integers(-300, 300),
)
def test_a_quaternion_at_any_scale_is_the_same_rotation(q, e):
    """Scaling by 10^e (up to 1e300, where the sum of squares overflows, and down to 1e-300, where it underflows)
    never changes the rotation; the reference is GTSAM's of the unscaled unit quaternion."""
    big = [c * 10.0**e for c in q]
    assert np.allclose(quaternion_to_rotation(big), _gtsam_rotation(*q), atol=1e-12)


def test_the_issues_overflowing_quaternion_in_odometry_is_180_degrees_about_1_1_0(tmp_path):
    p = tmp_path / "odometry.txt"
    p.write_text("1.0 1.1 0 0 0 1e300 1e300 0 0\n1.1 1.2 0 0 0 0 0 0 1e-300\n")
    _, _, rel = read_relative_poses(p)
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    rodrigues = 2 * np.outer(axis, axis) - np.eye(3)  # 180 degrees about axis: 2 a a^T - I
    assert np.allclose(rel[0][:3, :3], rodrigues, atol=1e-15) and np.allclose(rel[1][:3, :3], np.eye(3))


@pytest.mark.parametrize("q", ["0 0 0 0", "0 0 0 -0", "nan 0 0 1", "inf 0 0 1", "1e400 0 0 1"])
def test_zero_or_non_finite_quaternions_are_refused(tmp_path, q):
    p = tmp_path / "odometry.txt"
    p.write_text(f"1.0 1.1 0 0 0 {q}\n")
    with pytest.raises(JlawError, match="line 1"):
        read_relative_poses(p)
    with pytest.raises(JlawError):
        quaternion_to_rotation([float(c) for c in q.split()])


@pytest.mark.parametrize(
    "key, value, needle",
    [
        ("split", None, "'split' must be"),
        ("split", 5, "'split' must be"),
        ("seed", "x", "'seed' must be a non-negative integer"),
        ("index", [], "'index' must be a non-negative integer"),
        ("seed", True, "'seed' must be"),
        ("depth_scale", "abc", "depth_scale must be a number"),
        ("depth_scale", None, "depth_scale must be a number"),
        ("intrinsics", [16, 16, 12.0, 12.0, 7.5, 7.5], "must be an object"),
        ("intrinsics", {"width": 16, "height": 16, "fx": 0, "fy": 12.0, "cx": 7.5, "cy": 7.5}, "must be positive"),
        ("intrinsics", {"fx": 12.0, "fy": 12.0, "cx": 7.5, "cy": 7.5}, "need width and height"),
    ],
)
def test_scenes_info_refuses_a_bad_scene_json_in_one_line(tmp_path, key, value, needle):
    from clitools import cli, one_line_error

    from jlaw_gtsam.data.scenes import generate_scenes

    d = tmp_path / "sc"
    generate_scenes(d, frames=4, size=16, scenes=1, supersample=1, progress=False)
    meta = json.loads((d / "scene_00" / "scene.json").read_text())
    meta[key] = value
    (d / "scene_00" / "scene.json").write_text(json.dumps(meta))
    rc, _, err = cli(["scenes", "info", str(d)])
    one_line_error(rc, err, needle, command="scenes")
