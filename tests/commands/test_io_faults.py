"""A write that fails part-way (the file-size limit RLIMIT_FSIZE of a subprocess: EFBIG, as a full disk gives
ENOSPC, at any byte the limit picks) ends in one clear line and rc 2 for every command that writes: no h5py or
safetensors noise, no "internal error", no segfault, no temporary file and nothing finished-looking left; a
sequence run keeps its resumable sidecar and `--resume` then finishes it to the same result.
"""

from __future__ import annotations

import resource
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from clitools import CKPT, SUB_ENV, cli_subprocess, cut_sample, one_line_error  # noqa: E402
from sequences import shared_data  # noqa: E402

from jlaw_gtsam.data.tum import read_trajectory  # noqa: E402


def limited(argv, limit: int, cwd: Path) -> subprocess.CompletedProcess:
    """``jlaw ARGV`` in a subprocess that may write files of at most ``limit`` bytes (Python ignores SIGXFSZ,
    so a write past the limit fails with EFBIG, "File too large")."""

    def pre():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return subprocess.run(
        [sys.executable, "-m", "jlaw_gtsam.cli", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=300,
        env=SUB_ENV,
        cwd=cwd,
        preexec_fn=pre,
    )


def hidden(d: Path) -> list[str]:
    """Temporary files and directories the atomic writers use (``.NAME.XXXX.tmp``, ``.NAME.tmp-X``, ...)."""
    return sorted(str(p) for p in d.rglob(".*"))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = shared_data(tmp_path_factory)
    w = tmp_path_factory.mktemp("faults")
    shutil.copytree(root / "s0", w / "seq")
    shutil.copytree(root / "ckpt", w / "ck")
    return w


@pytest.mark.parametrize("online", [False, True])
def test_smooth_sequence_under_a_file_size_limit(world, tmp_path, online):
    flags = ["--online"] if online else []
    base = ["smooth", world / "seq", "--checkpoint", world / "ck", "--quiet", *flags]
    ref = tmp_path / "ref.h5"
    assert cli_subprocess([*base, "-o", ref, "--trajectory", tmp_path / "ref.txt"]).returncode == 0
    size = ref.stat().st_size
    # 1 kB: the sidecar's first piece fails; size - 1: everything but the last bytes of OUT.h5
    for limit, names in ((1000, "o.h5.partial"), (size - 1, "o.h5")):
        d = tmp_path / f"l{limit}"
        d.mkdir()
        p = limited([*base, "-o", "o.h5", "--trajectory", "o.txt"], limit, d)
        line = one_line_error(p.returncode, p.stderr, "cannot write", names, "File too large", command="smooth")
        assert ".tmp" not in line, line
        assert not (d / "o.h5").exists() and not (d / "o.txt").exists(), sorted(d.iterdir())  # none finished
        assert hidden(d) == []
        if limit == 1000:
            assert sorted(d.iterdir()) == []  # an early failure leaves nothing at all
            continue
        assert (d / "o.h5.partial" / "prepared.npz").is_file()  # what was finished is kept for --resume
        again = cli_subprocess([*base, "-o", d / "o.h5", "--trajectory", d / "o.txt", "--resume"])
        assert again.returncode == 0, again.stderr
        with h5py.File(d / "o.h5") as a, h5py.File(ref) as b:
            assert np.allclose(a["pose"][()], b["pose"][()], rtol=0, atol=1e-8)
        (ta, pa), (tb, pb) = read_trajectory(d / "o.txt"), read_trajectory(tmp_path / "ref.txt")
        assert np.array_equal(ta, tb) and np.allclose(pa, pb, rtol=0, atol=1e-8)


def test_smooth_recording_under_a_file_size_limit(tmp_path):
    rec = cut_sample(tmp_path / "rec.h5", episodes=[0, 1], steps=40)
    ref = tmp_path / "ref.h5"
    base = ["smooth", rec, "--checkpoint", CKPT, "--quiet"]
    assert cli_subprocess([*base, "-o", ref]).returncode == 0
    for limit, names in ((1000, "o.h5.partial/w000000.npz"), (ref.stat().st_size - 1, "o.h5")):
        d = tmp_path / f"l{limit}"
        d.mkdir()
        p = limited([*base, "-o", "o.h5"], limit, d)
        one_line_error(p.returncode, p.stderr, "cannot write", names, "File too large", command="smooth")
        assert not (d / "o.h5").exists() and hidden(d) == []


def test_eval_and_eval_model_json_under_a_file_size_limit(world, tmp_path):
    p = limited(["eval", world / "seq", world / "seq" / "groundtruth.txt", "--json", "o.json"], 100, tmp_path)
    one_line_error(p.returncode, p.stderr, "cannot write o.json", "File too large", command="eval")
    rec = cut_sample(tmp_path.parent / f"{tmp_path.name}-rec.h5", episodes=[0, 1], steps=40)
    p = limited(["eval-model", rec, "--json", "o.json", "--quiet"], 100, tmp_path)
    one_line_error(p.returncode, p.stderr, "cannot write o.json", "File too large", command="eval-model")
    assert sorted(tmp_path.iterdir()) == []


def test_train_tum_under_a_file_size_limit(world, tmp_path):
    argv = ["train", "tum", world / "seq", "-o", "ck", "--steps", "2", "--decoder-steps", "2", "--image-size", "16"]
    p = limited([*argv, "--latent-dim", "4", "--batch-size", "4", "--min-gap", "10", "--quiet"], 1000, tmp_path)
    one_line_error(p.returncode, p.stderr, "cannot write ck", "File too large", command="train")
    assert sorted(tmp_path.iterdir()) == []


@pytest.mark.parametrize("limit", [100, 3000])
def test_scenes_generate_under_a_file_size_limit(tmp_path, limit):
    # 100 B: the first image; 3 kB: the images fit, scene.json does not
    p = limited(
        ["scenes", "generate", "-o", "o", "--frames", "20", "--size", "32", "--scenes", "2", "--quiet"], limit, tmp_path
    )
    line = one_line_error(p.returncode, p.stderr, "cannot write o/scene_00", "File too large", command="scenes")
    assert ".partial" not in line, line
    assert sorted(tmp_path.iterdir()) == []  # the directory it created is gone again
