"""No sequence command ever writes over one of its inputs: every output option, every way of naming an input.

Each case must exit 2 with one line, before any work, and leave every input byte-identical (sha256 of every
file of the sequence, the checkpoint, the recording and the trajectory before and after).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sequences import private_copy, shared_data  # noqa: E402

from jlaw_gtsam.cli import main  # noqa: E402

ASSETS = Path(__file__).resolve().parents[2] / "jlaw_gtsam" / "assets"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A private copy of a sequence, its checkpoint, a trajectory, a PushT recording and checkpoint."""
    root = shared_data(tmp_path_factory)
    w = private_copy(tmp_path_factory, "outputs")
    shutil.copy(root / "s0" / "groundtruth.txt", w / "traj.txt")
    shutil.copy(ASSETS / "pusht_sample.h5", w / "rec.h5")
    shutil.copytree(ASSETS / "pusht_ckpt", w / "pck")
    (w / "out").mkdir()
    os.symlink(w / "traj.txt", w / "out" / "link_to_traj.txt")
    os.symlink(w / "seq" / "groundtruth.txt", w / "out" / "link_to_gt.txt")
    os.symlink(w / "ck" / "config.json", w / "out" / "link_to_config.h5")
    os.link(w / "traj.txt", w / "out" / "hardlink_traj.txt")
    os.link(w / "rec.h5", w / "out" / "hardlink_rec.h5")
    os.link(w / "ck" / "config.json", w / "out" / "hardlink_config.txt")
    image = sorted((w / "seq" / "rgb").iterdir())[0]  # a file deep in the input tree
    os.link(image, w / "out" / "hardlink_image.h5")
    os.link(image, w / "out" / "hardlink_image.json")
    return w


def _snapshot(w: Path) -> dict:
    out = {}
    for p in sorted(w.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(w))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _cases(w: Path) -> list[tuple[list[str], str]]:
    seq, ck, traj, rec, pck, o = (str(w / n) for n in ("seq", "ck", "traj.txt", "rec.h5", "pck", "out"))
    smooth = ["smooth", seq, "--checkpoint", ck, "--quiet"]
    ev = ["eval", seq, traj]
    evm = ["eval-model", rec, "--checkpoint", pck, "--quiet"]
    return [
        # eval --json
        (ev + ["--json", traj], "the input"),
        (ev + ["--json", f"{seq}/groundtruth.txt"], "the input"),
        (ev + ["--json", f"{seq}/rgb.txt"], "the input"),
        (ev + ["--json", f"{o}/../seq/odometry.txt"], "the input"),
        (ev + ["--json", f"{o}/link_to_traj.txt"], "the input"),
        (ev + ["--json", f"{o}/link_to_gt.txt"], "the input"),
        (ev + ["--json", f"{o}/hardlink_traj.txt"], "the same file"),
        (ev + ["--json", o], "is a directory"),
        (["eval", f"{seq}/groundtruth.txt", traj, "--json", f"{seq}/groundtruth.txt"], "the input"),
        (ev + ["--json", f"{o}/missing/x.json"], "does not exist"),
        (ev + ["--json", f"{o}/hardlink_image.json"], "the same file"),
        (ev + ["--json", ""], "needs a file name"),
        (evm + ["--json", ""], "needs a file name"),
        (smooth + ["-o", f"{o}/hardlink_image.h5", "--force"], "the same file"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/hardlink_image.json", "--force"], "the same file"),
        # eval-model --json
        (evm + ["--json", rec], "the input"),
        (evm + ["--json", f"{o}/hardlink_rec.h5"], "the same file"),
        (evm + ["--json", f"{pck}/config.json"], "the input"),
        (evm + ["--json", f"{pck}/weights.safetensors"], "the input"),
        (evm + ["--json", o], "is a directory"),
        # smooth SEQ -o / --trajectory
        (smooth + ["-o", f"{seq}/x.h5"], "the input"),
        (smooth + ["-o", f"{ck}/x.h5", "--force"], "the input"),
        (smooth + ["-o", f"{o}/link_to_config.h5", "--force"], "the input"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{ck}/config.json", "--force"], "the input"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{ck}/weights.safetensors", "--force"], "the input"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{seq}/groundtruth.txt", "--force"], "the input"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/link_to_gt.txt", "--force"], "the input"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/hardlink_config.txt", "--force"], "the same file"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/s.h5"], "name the same file"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", o], "is a directory"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/../seq/rgb.txt", "--force"], "the input"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/s.h5.partial"], "working directory"),
        (smooth + ["-o", f"{o}/s.h5", "--trajectory", f"{o}/s.h5.partial/t.txt"], "working directory"),
        # smooth REC.h5 -o
        (["smooth", rec, "-o", rec, "--force", "--quiet"], "the input"),
        (["smooth", rec, "-o", f"{o}/hardlink_rec.h5", "--force", "--quiet"], "is the input"),
        (["smooth", rec, "--checkpoint", pck, "-o", f"{pck}/x.h5", "--quiet"], "the input"),
        # several inputs: -o DIR inside an input
        (["smooth", seq, str(w / "seq2"), "--checkpoint", ck, "-o", f"{seq}/many", "--quiet"], "the input"),
        # train tum -o
        (["train", "tum", seq, "-o", seq, "--force", "--quiet"], "training sequence"),
        (["train", "tum", seq, "-o", str(w), "--force", "--quiet"], "training sequence"),
        (["train", "tum", seq, "-o", o, "--force", "--quiet"], "not a jlaw checkpoint directory"),
    ]


def test_no_output_option_overwrites_an_input(world, capsys):
    shutil.copytree(world / "seq", world / "seq2", dirs_exist_ok=True)
    before = _snapshot(world)
    for argv, needle in _cases(world):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, (argv, err)
        assert ".tmp" not in err and ".probe" not in err, err  # the target is named, never a temporary file
    assert _snapshot(world) == before
    assert not (world / "seq" / "many").exists()  # nothing created inside an input either


def test_unwritable_output_directory_fails_before_any_work(world, tmp_path, capsys):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only directories")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        argv = ["smooth", str(world / "seq"), "--checkpoint", str(world / "ck"), "-o", str(tmp_path / "o.h5")]
        assert main([*argv, "--trajectory", str(ro / "t.txt"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"cannot write {ro / 't.txt'}" in err, err
        assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.h5.partial").exists()
    finally:
        ro.chmod(0o700)


def test_eval_delta_beyond_the_matched_poses_is_refused(world, capsys):
    assert main(["eval", str(world / "seq"), str(world / "traj.txt"), "--delta", "48"]) == 2
    err = capsys.readouterr().err
    assert "--delta 48 needs more than 48 matched poses, found 48" in err and len(err.strip().splitlines()) == 1
    assert main(["eval", str(world / "seq"), str(world / "traj.txt"), "--delta", "47"]) == 0
    assert "nan" not in capsys.readouterr().out


@pytest.mark.parametrize("empty", [True, False])
def test_smooth_of_a_directory_that_is_no_sequence_says_what_is_missing(world, tmp_path, capsys, empty):
    d = tmp_path / "d"
    d.mkdir()
    if not empty:
        (d / "odometry.txt").write_text("")
    argv = ["smooth", str(d), "--checkpoint", str(world / "ck"), "-o", str(tmp_path / "o.h5")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert ("is empty" if empty else "has no rgb.txt") in err and "needs rgb.txt" in err, err
    assert not (tmp_path / "o.h5").exists()
