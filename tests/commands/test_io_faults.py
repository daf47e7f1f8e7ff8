"""A write that fails part-way (the file-size limit RLIMIT_FSIZE of a subprocess: EFBIG, as a full disk gives
ENOSPC, at any byte the limit picks) ends in one clear line and rc 2 for every command that writes: no h5py or
safetensors noise, no "internal error", no segfault, no temporary file and nothing finished-looking left; a
sequence run keeps its resumable sidecar and `--resume` then finishes it to the same result.
"""

from __future__ import annotations

import errno
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from clitools import CKPT, SUB_ENV, cli_subprocess, cut_sample, one_line_error  # noqa: E402
from sequences import private_copy  # noqa: E402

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
    return private_copy(tmp_path_factory, "faults")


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


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 1 MiB tmpfs (a real full disk: ENOSPC), where this process may mount one (root); else skipped."""
    d = tmp_path / "tmpfs"
    d.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=True)


def _fill(path: Path) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    try:
        for block in (4096, 256, 1):
            try:
                while True:
                    os.write(fd, b"\0" * block)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
    finally:
        os.close(fd)


@pytest.mark.parametrize("online, piece", [(False, "prepared.npz"), (True, "online.npz")])
def test_a_disk_that_fills_during_smooth_is_one_line_and_resumable(world, small_tmpfs, online, piece):
    """The disk fills (another process) after the guard's free-space check, once the run has saved a piece: the
    final write fails with ENOSPC, one line naming the output, nothing finished-looking; --resume then ends it."""
    d = small_tmpfs
    argv = ["smooth", world / "seq", "--checkpoint", world / "ck", "-o", d / "x.h5", "--trajectory", d / "x.txt"]
    argv += ["--quiet", *(["--online"] if online else [])]
    p = subprocess.Popen(
        [sys.executable, "-m", "jlaw_gtsam.cli", *map(str, argv)], stderr=subprocess.PIPE, text=True, env=SUB_ENV
    )
    t0 = time.monotonic()
    while not (d / "x.h5.partial" / piece).is_file() and p.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.002)
    _fill(d / "fill")
    err = p.communicate(timeout=300)[1]
    if p.returncode == 0:
        pytest.skip("the run finished before the disk was full (a fast machine)")
    one_line_error(p.returncode, err, "cannot write", "No space left on device", command="smooth")
    assert not (d / "x.h5").exists() and not (d / "x.txt").exists() and hidden(d) == []
    (d / "fill").unlink()
    assert cli_subprocess([*argv, "--resume"]).returncode == 0
    assert (d / "x.h5").is_file() and (d / "x.txt").is_file() and not (d / "x.h5.partial").exists()


def test_read_only_media_are_refused_before_any_work(world, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    src = tmp_path / "src"
    src.mkdir()
    if subprocess.run(["mount", "--bind", str(src), str(ro)], capture_output=True).returncode:
        pytest.skip("cannot bind-mount here")
    try:
        if subprocess.run(["mount", "-o", "remount,ro,bind", str(ro)], capture_output=True).returncode:
            pytest.skip("cannot remount read-only here")
        seq, ck = world / "seq", world / "ck"
        for argv, name in (
            (["smooth", seq, "--checkpoint", ck, "-o", ro / "x.h5", "--quiet"], ro / "x.h5"),
            (["smooth", seq, "--checkpoint", ck, "-o", tmp_path / "x.h5", "--trajectory", ro / "x.txt"], ro / "x.txt"),
            (["eval", seq, seq / "groundtruth.txt", "--json", ro / "x.json"], ro / "x.json"),
            (["train", "tum", seq, "-o", ro / "ck", "--min-gap", "10", "--quiet"], ro / "ck"),
        ):
            t0 = time.monotonic()
            p = cli_subprocess(argv)
            one_line_error(p.returncode, p.stderr.decode(), "cannot write", str(name), "Read-only file system")
            assert time.monotonic() - t0 < 60  # before the work (training alone takes minutes)
        assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()
    finally:
        subprocess.run(["umount", str(ro)], check=True)
