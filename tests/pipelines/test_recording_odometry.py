"""A recording laid out as a TUM download (no odometry.txt, no intrinsics): export, association, camera
detection, computed odometry with its cache, bad input, and `jlaw smooth` / `jlaw eval` on it."""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from clitools import cli, one_line_error  # noqa: E402
from sequences import shared_data  # noqa: E402

from jlaw_gtsam.core.errors import JlawError  # noqa: E402
from jlaw_gtsam.core.lie import relative, se3_exp, se3_log  # noqa: E402
from jlaw_gtsam.data.camera import TUM_CAMERAS, detect_camera, parse_camera, resolve_camera  # noqa: E402
from jlaw_gtsam.data.sequence import load_sequence  # noqa: E402
from jlaw_gtsam.data.tum import associate, read_image_list, read_trajectory  # noqa: E402
from jlaw_gtsam.data.tum_download import ExportOptions, export_tum  # noqa: E402
from jlaw_gtsam.pipelines.recording_odometry import rgb_steps, with_computed_odometry  # noqa: E402
from jlaw_gtsam.slam.rgbd_odometry import StreamOdometry  # noqa: E402


@pytest.fixture(scope="module")
def download(tmp_path_factory) -> Path:
    parent = tmp_path_factory.mktemp("downloads")
    return export_tum(parent, name="tiny", seed=0, index=1, options=ExportOptions(frames=24, width=320, height=240))


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def test_export_is_laid_out_as_a_download(download):
    assert download.name == "rgbd_dataset_freiburg1_tiny"
    names = {p.name for p in download.iterdir()}
    assert names == {"rgb", "depth", "rgb.txt", "depth.txt", "groundtruth.txt", "accelerometer.txt"}
    for f in ("rgb.txt", "depth.txt", "groundtruth.txt", "accelerometer.txt"):
        head = _lines(download / f)[:3]
        assert all(ln.startswith("#") for ln in head) and head[1].startswith("# file: '")
    rgb, depth = read_image_list(download / "rgb.txt"), read_image_list(download / "depth.txt")
    gt_t, _ = read_trajectory(download / "groundtruth.txt")
    assert 0.009 < np.median(np.diff(gt_t)) < 0.011  # 100 Hz
    # depth frames 10-30 ms after their colour frame, on their own clock
    prev = np.searchsorted(rgb.stamps, depth.stamps) - 1
    off = (depth.stamps - rgb.stamps[np.maximum(prev, 0)])[prev >= 0]
    assert off.min() > 0.009 and np.mean(off < 0.031) > 0.9  # (a dropped rgb frame makes one longer)
    from PIL import Image

    with Image.open(download / depth.fields[0][0]) as im:
        d = np.asarray(im)
    assert d.dtype == np.uint16 and d.shape == (240, 320) and (d == 0).any() and d.max() > 5000


def test_association_with_offsets_and_gaps():
    rng = np.random.default_rng(3)
    a = 100.0 + np.arange(60) / 30.0
    b = a + rng.uniform(0.01, 0.03, len(a))
    b = np.delete(b, [5, 6, 7, 30])  # a gap of three frames and a single drop
    got = associate(a, b, 0.02)

    # independent: every candidate pair sorted by distance, taken greedily, each index once (TUM's associate.py)
    cand = sorted((abs(x - y), i, j) for i, x in enumerate(a) for j, y in enumerate(b) if abs(x - y) < 0.02)
    ua, ub, ref = set(), set(), []
    for _, i, j in cand:
        if i not in ua and j not in ub:
            ua.add(i)
            ub.add(j)
            ref.append((i, j))
    assert got == sorted(ref)
    assert all(abs(a[i] - b[j]) < 0.02 for i, j in got)
    assert not any(i in (5, 6) for i, _ in got)  # no depth frame near them


def test_rgb_steps_are_exact_for_constant_velocity():
    w, v = np.array([0.01, -0.02, 0.005]), np.array([0.03, 0.0, -0.01])  # per 1/30 s

    def pose(t):  # constant angular velocity, constant linear velocity (what interpolate_poses assumes)
        T = se3_exp(np.r_[w * t * 30.0, 0, 0, 0])
        T[:3, 3] = v * t * 30.0
        return T

    s = 5.0 + np.arange(8) / 30.0 + 0.02
    s[4:] += 1 / 30.0  # a dropped depth frame: one interval is twice as long
    P = np.stack([pose(t - s[0]) for t in s])
    cov = np.stack([np.eye(6) * (k + 1) for k in range(len(s) - 1)])
    odo = StreamOdometry(s, np.arange(len(s)), P, None, cov, np.ones(len(s) - 1, bool), [""] * (len(s) - 1))
    rgb = 5.0 + np.arange(9) / 30.0  # starts before the first depth stamp and ends after the last
    rel, covs, ok = rgb_steps(odo, rgb)
    for k in range(len(rgb) - 1):
        want = relative(pose(rgb[k] - s[0]), pose(rgb[k + 1] - s[0]))
        assert np.allclose(rel[k], want, atol=1e-9), k
    # an RGB interval gets the share of each depth step it covers: here by hand, for the first three
    share = lambda a, b, lo, hi: max(0.0, min(b, hi) - max(a, lo)) / (s[1:] - s[:-1])  # noqa: E731
    for k in range(3):
        lo, hi = np.r_[-np.inf, s[1:-1]], np.r_[s[1:-1], np.inf]
        c = sum(share(rgb[k], rgb[k + 1], lo[j], hi[j])[j] * (j + 1) for j in range(len(s) - 1))
        assert np.allclose(covs[k], c * np.eye(6)), k
    assert ok.all()
    odo.ok[2] = False
    _, _, ok = rgb_steps(odo, rgb)
    assert not ok.all() and ok.sum() >= len(ok) - 2


def test_camera_from_the_option_the_name_or_an_error(tmp_path):
    assert detect_camera(tmp_path / "rgbd_dataset_freiburg2_desk") == "fr2"
    assert detect_camera(tmp_path / "my_recording") is None
    cam, scale = parse_camera("fr3")
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == TUM_CAMERAS["fr3"] and scale == 5000.0
    cam, scale = parse_camera("500,501,320,240,1000")
    assert (cam.fx, cam.fy, cam.cx, cam.cy, scale) == (500, 501, 320, 240, 1000)
    f = tmp_path / "cam.txt"
    f.write_text("# fx fy cx cy\n525 525 319.5 239.5\n")
    assert parse_camera(str(f))[0].fx == 525
    for bad, needle in (("fr9", "--camera"), ("1,2,3", "4 or 5 numbers"), ("-1,2,3,4", "positive")):
        with pytest.raises(JlawError, match=needle):
            parse_camera(bad)
    d = tmp_path / "rgbd_dataset_freiburg1_room"
    assert resolve_camera(d, None)[2] == "fr1 (from the directory name)"
    with pytest.raises(JlawError, match="pass --camera fr1"):
        resolve_camera(tmp_path / "my_recording", None)


def test_computed_odometry_is_cached_beside_the_output_and_the_input_is_untouched(download, tmp_path):
    before = tree_digest(download)
    seq = load_sequence(download, require_odometry=False)
    assert seq.odometry is None and seq.camera is None
    lines = []
    a = with_computed_odometry(seq, cache_dir=tmp_path, say=lines.append)
    assert a.odometry.shape == (len(seq) - 1, 4, 4) and a.odometry_covariance.shape == (len(seq) - 1, 6, 6)
    assert a.camera.fx == TUM_CAMERAS["fr1"][0] and "from the directory name" in a.odometry_info["source"]
    caches = list(tmp_path.glob("*.odometry-*.npz"))
    assert len(caches) == 1 and (caches[0].with_suffix(".json")).is_file()
    b = with_computed_odometry(seq, cache_dir=tmp_path, say=lines.append)
    assert np.array_equal(a.odometry, b.odometry) and any("read from the cache" in ln for ln in lines)
    assert tree_digest(download) == before
    # against ground truth at the RGB stamps: millimetres per step on 320 x 240 Kinect-like depth
    gt_t, gt_p = read_trajectory(download / "groundtruth.txt")
    from jlaw_gtsam.data.tum_download import interpolate_poses

    G = interpolate_poses(gt_t, gt_p, seq.timestamps)
    e = [np.linalg.norm(se3_log(relative(a.odometry[k], relative(G[k], G[k + 1])))[3:]) for k in range(len(G) - 1)]
    steps = [np.linalg.norm(relative(G[k], G[k + 1])[:3, 3]) for k in range(len(G) - 1)]
    assert np.sqrt(np.mean(np.square(e))) < 0.3 * np.sqrt(np.mean(np.square(steps)))
    with pytest.raises(JlawError, match="must not be written into the input"):
        with_computed_odometry(seq, cache_dir=download / "rgb")


def test_bad_input_is_a_reported_skip_or_a_clear_error(download, tmp_path):
    d = tmp_path / "rgbd_dataset_freiburg1_bad"
    shutil.copytree(download, d)
    depth = read_image_list(d / "depth.txt")
    (d / depth.fields[3][0]).unlink()  # a missing depth image
    (d / depth.fields[6][0]).write_bytes(b"\x89PNG\r\n\x1a\n not really")  # a corrupt one
    seq = load_sequence(d, require_odometry=False, check_files=False)
    out = with_computed_odometry(seq, cache_dir=tmp_path)
    skipped = dict(out.odometry_info["report"] and [(ln.split(":")[0], ln) for ln in out.odometry_info["report"]])
    assert out.odometry_info["skipped_frames"] == 2 and "depth frame 3" in skipped and "depth frame 6" in skipped
    assert "does not exist" in skipped["depth frame 3"] and "cannot read image" in skipped["depth frame 6"]
    assert out.odometry.shape[0] == len(seq) - 1 and np.isfinite(out.odometry).all()
    # frames whose depth could not be read are not handed to the loop verifier
    bad = {(d / depth.fields[k][0]).resolve() for k in (3, 6)}
    assert not any(f is not None and f.resolve() in bad for f in out.depth_files)
    # an rgb.txt that points outside the directory
    outside = tmp_path / "x.png"
    shutil.copy(d / read_image_list(d / "rgb.txt").fields[0][0], outside)
    text = (d / "rgb.txt").read_text().splitlines()
    text[3] = text[3].split()[0] + " ../x.png"
    (d / "rgb.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(JlawError, match="lies outside the sequence directory"):  # refused where the list is read
        with_computed_odometry(load_sequence(d, require_odometry=False, check_files=False), cache_dir=tmp_path)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return shared_data(tmp_path_factory) / "ckpt"


def test_smooth_and_eval_on_a_download(download, ckpt, tmp_path):
    before = tree_digest(download)
    out, traj = tmp_path / "o.h5", tmp_path / "o.txt"
    rc, _, err = cli(
        ["smooth", download, "--checkpoint", ckpt, "-o", out, "--trajectory", traj, "--solver", "pose-graph"]
    )
    assert rc == 0, err
    assert "computing depth odometry" in err and "failed step(s)" in err
    assert tree_digest(download) == before  # input byte-identical, nothing written into it
    assert len(list(tmp_path.glob("rgbd_dataset_freiburg1_tiny.odometry-*.npz"))) == 1
    rgb = [ln.split()[0] for ln in _lines(download / "rgb.txt") if not ln.startswith("#")]
    assert [ln.split()[0] for ln in _lines(traj) if not ln.startswith("#")] == rgb  # at the RGB stamps
    rc, printed, err = cli(["eval", download, traj])
    assert rc == 0, err
    # evo's ATE of the same files (evo_ape tum groundtruth.txt TRAJ.txt -a)
    fi = pytest.importorskip("evo.tools.file_interface")
    from evo.core import metrics, sync

    ref = fi.read_tum_trajectory_file(str(download / "groundtruth.txt"))
    est = fi.read_tum_trajectory_file(str(traj))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert f"{ape.get_statistic(metrics.StatisticsType.rmse):.4f}" in printed, printed
    # a second run reads the cached odometry
    rc, _, err = cli(["smooth", download, "--checkpoint", ckpt, "-o", out, "--solver", "pose-graph", "--force"])
    assert rc == 0 and "read from the cache" in err, err


def test_smooth_names_the_camera_option_when_it_cannot_know(download, ckpt, tmp_path):
    d = tmp_path / "my_recording"
    shutil.copytree(download, d)
    rc, _, err = cli(["smooth", d, "--checkpoint", ckpt, "-o", tmp_path / "o.h5", "--solver", "pose-graph"])
    one_line_error(rc, err, "--camera", command="smooth")
    rc, _, err = cli(["smooth", d, "--checkpoint", ckpt, "-o", tmp_path / "o.h5", "--camera", "fr7"])
    one_line_error(rc, err, "--camera", "fr7", command="smooth")
    (d / "depth.txt").unlink()
    rc, _, err = cli(["smooth", d, "--checkpoint", ckpt, "-o", tmp_path / "o.h5", "--camera", "fr1"])
    one_line_error(rc, err, "no odometry.txt and no depth.txt", command="smooth")


def test_train_tum_reads_a_download_with_computed_odometry(download, tmp_path):
    from jlaw_gtsam.pipelines.sequence_train import load_training_sequences, motion_sigmas

    before = tree_digest(download)
    (d,) = load_training_sequences([download], 16, camera="fr1", cache_dir=tmp_path)
    assert d.odometry_source.startswith("computed from depth.txt (camera --camera fr1)")
    assert d.actions.shape == (len(d.seq) - 1, 6) and np.isfinite(d.actions).all()
    assert len(list(tmp_path.glob("*.odometry-*.npz"))) == 1 and tree_digest(download) == before
    # the checkpoint's motion sigmas are measured on the computed odometry (not the defaults)
    sig, source = motion_sigmas([d] * 2)
    assert source.startswith("per-axis RMS") and max(sig[3:]) > 2e-4
    with pytest.raises(JlawError, match="cache directory"):
        load_training_sequences([download], 16)


def test_the_odometry_factors_use_each_steps_covariance(download, ckpt, tmp_path):
    import gtsam

    from jlaw_gtsam.core.keys import X
    from jlaw_gtsam.pipelines.sequence import FrameGraph, SequenceOptions, load_sequence_model, prepare

    seq = with_computed_odometry(load_sequence(download, require_odometry=False), cache_dir=tmp_path)
    model = load_sequence_model(ckpt)
    opts = SequenceOptions(solver="pose-graph").validate()
    fg = FrameGraph(prepare(seq, model, opts), model, opts)
    graph, _ = fg.whole()
    mot = [graph.at(k) for k, t in enumerate(graph.terms) if t == "mot"]
    assert len(mot) == len(seq) - 1
    rng = np.random.default_rng(1)
    for k in (0, 5, len(mot) - 1):
        eps = 0.01 * rng.standard_normal(6)
        x0 = se3_exp(0.1 * rng.standard_normal(6))
        x1 = x0 @ seq.odometry[k] @ se3_exp(eps)
        v = gtsam.Values()
        v.insert(X(k), gtsam.Pose3(x0))
        v.insert(X(k + 1), gtsam.Pose3(x1))
        # a BetweenFactor's error is 0.5 eps^T C^-1 eps for X_k^-1 X_k+1 = odometry * Exp(eps)
        want = 0.5 * eps @ np.linalg.solve(seq.odometry_covariance[k], eps)
        assert mot[k].error(v) == pytest.approx(want, rel=1e-6)
