"""`jlaw train tum`, `jlaw smooth SEQ_DIR...`, `jlaw eval`: the SE(3) sequence workflow from the command line."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sequences import shared_data  # noqa: E402

from jlaw_gtsam.cli import main  # noqa: E402
from jlaw_gtsam.data.tum import read_trajectory  # noqa: E402

#: datasets whose values are timings (they differ between any two runs)
TIMING = {"online_step_seconds"}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_data(tmp_path_factory)


def one_line_error(capsys, needle: str) -> None:
    err = capsys.readouterr().err
    assert needle in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_train_tum_writes_a_checkpoint_with_its_metrics(root, tmp_path, capsys):
    out = tmp_path / "ck"
    argv = ["train", "tum", str(root / "s1"), str(root / "s2"), "-o", str(out), "--steps", "3"]
    argv += ["--decoder-steps", "5", "--image-size", "16", "--latent-dim", "4", "--min-gap", "10", "--quiet"]
    assert main(argv) == 0
    assert "held out" in capsys.readouterr().out
    meta = json.loads((out / "config.json").read_text())["meta"]
    assert meta["kind"] == "jlaw-se3-sequence" and meta["metrics"]["heldout_decoder_rms"] > 0
    assert main(argv) == 2  # exists
    one_line_error(capsys, "--force")
    assert main(["train", "tum", str(tmp_path), "-o", str(tmp_path / "x")]) == 2
    one_line_error(capsys, "no rgb.txt")


def test_smooth_eval_and_evo_agree(root, tmp_path, capsys):
    out, traj = tmp_path / "o.h5", tmp_path / "o.txt"
    argv = ["smooth", str(root / "s0"), "--checkpoint", str(root / "ckpt"), "-o", str(out), "--trajectory", str(traj)]
    assert main(argv + ["--quiet"]) == 0
    lines = [ln for ln in traj.read_text().splitlines() if not ln.startswith("#")]
    rgb = [ln.split()[0] for ln in (root / "s0" / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    assert [ln.split()[0] for ln in lines] == rgb  # one pose per frame of rgb.txt, the same stamps
    with h5py.File(out) as f:
        for k in ("pose", "latent", "pose_sigma", "latent_sigma", "loops/pose_loops", "landmarks/assignments"):
            assert k in f, k
        assert json.loads(f.attrs["options"])["solver"] == "alternating"
    js = tmp_path / "eval.json"
    assert main(["eval", str(root / "s0"), str(traj), "--odometry", "--json", str(js)]) == 0
    printed = capsys.readouterr().out
    assert "ATE rmse" in printed and "odometry" in printed
    rows = json.loads(js.read_text())["rows"]
    # evo's reading of the same files gives the same ATE and RPE
    file_interface = pytest.importorskip("evo.tools.file_interface")
    from evo.core import metrics, sync

    ref = file_interface.read_tum_trajectory_file(str(root / "s0" / "groundtruth.txt"))
    est = file_interface.read_tum_trajectory_file(str(traj))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert rows[0]["ate_rmse"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    est = file_interface.read_tum_trajectory_file(str(traj))
    ref = file_interface.read_tum_trajectory_file(str(root / "s0" / "groundtruth.txt"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    for relation, key in (
        (metrics.PoseRelation.translation_part, "rpe_trans_rmse"),
        (metrics.PoseRelation.rotation_angle_deg, "rpe_rot_rmse_deg"),
    ):
        r = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames)
        r.process_data((ref, est))
        assert rows[0][key] == pytest.approx(r.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    _, poses = read_trajectory(traj)
    assert len(poses) == 48


def _datasets(path: Path) -> dict:
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_many_sequences_serial_and_on_local_ray_are_bitwise_equal(root, tmp_path, capsys):
    pytest.importorskip("ray")
    a = tmp_path / "a"
    shutil.copytree(root / "s0", a)
    ins = [str(root / "s0"), str(a)]
    common = ["--checkpoint", str(root / "ckpt"), "--solver", "joint", "--quiet"]
    assert main(["smooth", *ins, "-o", str(tmp_path / "serial"), *common]) == 0
    assert main(["smooth", *ins, "-o", str(tmp_path / "ray"), "--ray", "local", *common]) == 0
    for name in ("s0", "a"):
        s, r = _datasets(tmp_path / "serial" / f"{name}.h5"), _datasets(tmp_path / "ray" / f"{name}.h5")
        assert s.keys() == r.keys()
        for k in s:
            if k not in TIMING:  # geometric loop proposals have no probability (NaN): NaN equals NaN here
                assert np.array_equal(s[k], r[k], equal_nan=s[k].dtype.kind == "f"), k
        assert (tmp_path / "ray" / f"{name}.txt").read_text() == (tmp_path / "serial" / f"{name}.txt").read_text()
    # a finished directory is kept with --resume, refused without
    assert main(["smooth", *ins, "-o", str(tmp_path / "serial"), *common]) == 2
    one_line_error(capsys, "--force")
    assert main(["smooth", *ins, "-o", str(tmp_path / "serial"), "--resume", *common]) == 0


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--solver", "magic"], "--solver must be one of"),
        (["--lag", "5"], "--lag needs --online"),
        (["--online", "--solver", "pose-only"], "batch only"),
    ],
)
def test_bad_sequence_options_are_one_line(root, tmp_path, capsys, extra, needle):
    argv = ["smooth", str(root / "s0"), "--checkpoint", str(root / "ckpt"), "-o", str(tmp_path / "o.h5"), *extra]
    assert main(argv) == 2
    one_line_error(capsys, needle)


def test_input_and_output_errors_are_one_line(root, tmp_path, capsys):
    s0, ck = str(root / "s0"), str(root / "ckpt")
    cases = [
        (["smooth", s0, "-o", str(tmp_path / "o.h5")], "needs --checkpoint"),
        (["smooth", s0, "--checkpoint", str(tmp_path), "-o", str(tmp_path / "o.h5")], "config.json"),
        (["smooth", s0, "--checkpoint", ck, "-o", str(tmp_path / "o.txt")], ".h5"),
        (["smooth", s0, "--checkpoint", ck, "-o", str(root / "s0" / "o.h5")], "lies inside the input"),
        (["smooth", s0, s0, "--checkpoint", ck, "-o", str(tmp_path / "d")], "several inputs are named"),
        (["smooth", s0, str(tmp_path / "none"), "--checkpoint", ck, "-o", str(tmp_path / "d")], "no such file"),
        (
            ["smooth", s0, str(root / "s1"), "--checkpoint", ck, "-o", str(tmp_path / "d"), "--trajectory", "t.txt"],
            "--trajectory",
        ),
        (["eval", s0], "at least one trajectory"),
        (["eval", s0, str(tmp_path / "missing.txt")], "missing"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        one_line_error(capsys, needle)
    # a PushT checkpoint is not a sequence checkpoint
    from jlaw_gtsam.pipelines.pusht import resolve_checkpoint

    assert main(["smooth", s0, "--checkpoint", str(resolve_checkpoint()), "-o", str(tmp_path / "o.h5")]) == 2
    one_line_error(capsys, "not an SE(3) sequence checkpoint")
