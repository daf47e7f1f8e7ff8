"""Issue 13, defects 1-12: one test per defect (several cases parametrized), each asserting the CORRECT behaviour.

Every test goes through the ``jlaw`` command (in-process ``main`` or ``python -m jlaw_gtsam.cli``), real files
and real GTSAM, or the public names ``jlaw_gtsam.data.recording.{Recording, write_recording}`` and
``jlaw_gtsam.models.checkpoint.{load_checkpoint, save_checkpoint}``.

Conventions: "a clean refusal" is exit status 2 with one line ``jlaw CMD: error: ...`` naming the file or
option (``clitools.one_line_error``); "before any work" is checked on what the command prints while it works
(``encoding ...``, ``phase 1: ...``, the demo's table) and, where a defect would make the test slow, with a
deadline (``cli(..., deadline=)``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from clitools import (
    CKPT,
    SUB_ENV,
    cli,
    cli_subprocess,
    cut_sample,
    finished_windows,
    g2o_example,
    interrupted_smooth,
    kill,
    mode,
    one_line_error,
    sha,
    start_cli,
    wait_for_windows,
)

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.recording import Recording, write_recording
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    """Small recordings cut from the shipped sample: short (2 x 20 steps), four (4 x 40), long (2 x 100)."""
    d = tmp_path_factory.mktemp("recs")
    return {
        "short": cut_sample(d / "short.h5", (0, 1), 20),
        "four": cut_sample(d / "four.h5", (0, 1, 2, 3), 40),
        "long": cut_sample(d / "long.h5", (0, 1), 100),
    }


@pytest.fixture
def ckpt_copy(tmp_path):
    dst = tmp_path / "ckpt"
    shutil.copytree(CKPT, dst)
    return dst


@pytest.fixture
def umask():
    """Set a umask for the test (call it with the mask); the old one is restored after."""
    old = os.umask(0o022)
    os.umask(old)

    def set_(mask):
        os.umask(mask)
        return mask

    yield set_
    os.umask(old)


def _write_h5(path, columns: dict, ep_len, ep_offset):
    with h5py.File(path, "w") as f:
        f["ep_len"] = ep_len
        f["ep_offset"] = ep_offset
        for k, v in columns.items():
            f[k] = v
    return path


def _columns(n, pixels=(4, 4)):
    return {
        "pixels": np.zeros((n, *pixels, 3), np.uint8),
        "action": np.zeros((n, 2)),
        "proprio": np.zeros((n, 4)),
        "state": np.zeros((n, 7)),
    }


# ===================================================================================== 1. segfault

_OPEN_SCRIPT = textwrap.dedent("""
    import sys
    from jlaw_gtsam.data.recording import Recording
    from jlaw_gtsam.core.errors import JlawError
    try:
        Recording.open(sys.argv[1]).close()
    except JlawError as exc:
        print("JlawError:", exc)
        sys.exit(3)
""")


def _wrapping(n):
    """ep_len values whose int64 sum wraps around to ``n``, with the (wrapped) offsets that match them."""
    return {
        "issue": np.array([2**62] * 3 + [2**62 + n], np.int64),
        "two_max": np.array([2**63 - 1, 2**63 - 1, n + 2], np.int64),
    }


@pytest.mark.parametrize("case", ["issue", "two_max"])
def test_01_wrapping_ep_len_is_refused_not_a_crash(tmp_path, case):
    n = 8
    lengths = _wrapping(n)[case]
    with np.errstate(over="ignore"):
        offsets = np.r_[0, np.cumsum(lengths)[:-1]].astype(np.int64)
    path = _write_h5(tmp_path / "crafted.h5", _columns(n), lengths, offsets)
    # the reader, in a subprocess so that a crash is seen as a signal
    r = subprocess.run([sys.executable, "-c", _OPEN_SCRIPT, str(path)], capture_output=True, timeout=120, env=SUB_ENV)
    assert r.returncode == 3, (
        f"Recording.open: return code {r.returncode} (negative = killed by a signal), "
        f"expected one JlawError; stderr: {r.stderr.decode()[-800:]}"
    )
    assert "ep_len" in r.stdout.decode() and str(path) in r.stdout.decode()
    # and the command
    r = cli_subprocess(["smooth", path, "-o", tmp_path / "out.h5", "--quiet"])
    one_line_error(r.returncode, r.stderr.decode(), "ep_len", path, command="smooth")
    assert not (tmp_path / "out.h5").exists() and not (tmp_path / "out.h5.partial").exists()


# ===================================================================================== 2. posegraph -o IN


@pytest.mark.parametrize("how", ["same", "symlink", "hardlink", "dotdot"])
def test_02_posegraph_refuses_to_overwrite_its_input(tmp_path, how):
    src = tmp_path / "graph.g2o"
    shutil.copy(g2o_example(), src)
    os.chmod(src, 0o644)
    before = sha(src)
    out = {
        "same": src,
        "symlink": tmp_path / "link.g2o",
        "hardlink": tmp_path / "hard.g2o",
        "dotdot": tmp_path / "sub" / ".." / "graph.g2o",
    }[how]
    (tmp_path / "sub").mkdir()
    if how == "symlink":
        out.symlink_to(src)
    elif how == "hardlink":
        os.link(src, out)
    rc, _, err = cli(["posegraph", src, "-o", out, "-q"])
    one_line_error(rc, err, str(out), command="posegraph")
    assert sha(src) == before and mode(src) == 0o644  # the input is untouched


# ===================================================================================== 3. --resume mixes models


def test_03_resume_after_the_checkpoint_changed_does_not_mix_models(tmp_path, recs, ckpt_copy):
    out = tmp_path / "out.h5"
    common = ["--checkpoint", ckpt_copy, "--pred-sigma", "0.05", "--obs-sigma", "0.025", "--episodes", "0,1"]
    sidecar = interrupted_smooth(recs["long"], out, common, windows=3)
    # the checkpoint's weights change in place (same directory, same options)
    ck = load_checkpoint(ckpt_copy)
    with torch.no_grad():
        for p in ck.components["predictor"].parameters():
            p.mul_(1.5)
    save_checkpoint(ckpt_copy, ck.components, meta=ck.meta)
    args = ["smooth", recs["long"], "--window", "4", "--quiet", *common]
    rc, _, err = cli([*args, "-o", out, "--resume"])
    clean = tmp_path / "clean.h5"
    assert cli([*args, "-o", clean])[0] == 0
    if rc == 2:  # refusing is correct: the sidecar was made with another checkpoint
        one_line_error(rc, err, sidecar.name, command="smooth")
        return
    assert rc == 0, err
    with h5py.File(out, "r") as a, h5py.File(clean, "r") as b:
        diff = float(np.abs(a["latent"][:] - b["latent"][:]).max())
    assert diff == 0.0, (
        f"the resumed output mixes the old checkpoint's windows with the new one's: latent "
        f"differs from a clean run by {diff:.3g}"
    )


def test_03_model_cache_sees_a_checkpoint_rewritten_in_place(ckpt_copy):
    """The in-process cache of `load_model` (notebooks, tests, long-lived workers) must not serve old weights."""
    from jlaw_gtsam.pipelines.pusht import load_model

    first = load_model(ckpt_copy)
    assert load_model(ckpt_copy) is first  # still a cache
    ck = load_checkpoint(ckpt_copy)
    with torch.no_grad():
        for p in ck.components["predictor"].parameters():
            p.mul_(1.5)
    save_checkpoint(ckpt_copy, ck.components, meta=ck.meta)
    second = load_model(ckpt_copy)
    old = [p.detach().clone() for p in first.predictor.parameters()]
    new = [p.detach() for p in second.predictor.parameters()]
    assert second is not first and any(not torch.equal(a, b) for a, b in zip(old, new))


# ===================================================================================== 4. late option errors


@pytest.mark.parametrize(
    "bad, option",
    [
        (["--obs-sigma", "inf"], "--obs-sigma"),
        (["--pred-sigma", "inf"], "--pred-sigma"),
        (["--pred-sigma", "1e-300"], "--pred-sigma"),
        (["--coupling", "--mask", "outage:2", "--couple-weight", "inf"], "--couple-weight"),
        (["--loops", "state", "--loop-weight", "inf"], "--loop-weight"),
        (["--loops", "state", "--loop-cauchy", "inf"], "--loop-cauchy"),
    ],
)
def test_04_bad_option_values_are_refused_before_any_work_and_leave_nothing(tmp_path, recs, bad, option):
    out = tmp_path / "out.h5"
    rc, _, err = cli(["smooth", recs["short"], "-o", out, "--window", "4", "--episodes", "0", *bad])  # not --quiet
    assert rc == 2, err[-1500:]
    assert not Path(str(out) + ".partial").exists(), "a sidecar was left behind: the next run is told --resume"
    assert not out.exists()
    assert "encoding" not in err, f"the option was checked only after the frames were encoded: {err[-600:]!r}"
    one_line_error(rc, err, option, command="smooth")


# ===================================================================================== 5. corrupt sidecar


@pytest.fixture(scope="module")
def interrupted(recs, tmp_path_factory):
    """The sidecar of a `jlaw smooth` killed after 3 finished windows (copied by each test under a new name)."""
    d = tmp_path_factory.mktemp("interrupted")
    sidecar = interrupted_smooth(recs["long"], d / "out.h5", ["--episodes", "0,1"], windows=3)
    assert (sidecar / "w000002.npz").is_file()
    return d, sidecar


def _corrupt(sidecar: Path, how: str) -> str:
    if how == "truncated-window":
        p = sidecar / "w000002.npz"
        p.write_bytes(p.read_bytes()[:100])
    elif how == "empty-options":
        p = sidecar / "options.json"
        p.write_text("")
    elif how == "stray-file":
        p = sidecar / "wabc.npz"
        p.write_bytes(b"")
    return p.name


@pytest.mark.parametrize("how", ["truncated-window", "empty-options", "stray-file"])
def test_05_corrupt_sidecar_is_refused_or_recomputed_naming_the_file(interrupted, recs, how):
    d, original = interrupted
    out = d / f"{how}.h5"
    sidecar = Path(str(out) + ".partial")
    shutil.copytree(original, sidecar)
    bad = _corrupt(sidecar, how)
    before = sorted(p.name for p in sidecar.iterdir())
    rc, _, err = cli(
        ["smooth", recs["long"], "-o", out, "--window", "4", "--quiet", "--episodes", "0,1", "--resume"], deadline=60
    )
    if rc == 0:  # recomputing the bad window (or ignoring a stray file) is correct too
        assert out.is_file() and not sidecar.exists()
        return
    one_line_error(rc, err, bad, command="smooth")
    after = sorted(p.name for p in sidecar.iterdir())
    assert after == before, "the sidecar was checked only after solving the other windows"


# ===================================================================================== 6. unvalidated inputs


def _ckpt_with_frameskip(dst: Path, value) -> Path:
    """The meta's frameskip set to ``value``; the shipped checkpoint also has one at the top level, which would
    win (Checkpoint.frameskip), so it goes: the meta is then where the loader reads it."""
    cfg = json.loads((dst / "config.json").read_text())
    cfg.pop("frameskip", None)
    cfg["meta"]["frameskip"] = value
    (dst / "config.json").write_text(json.dumps(cfg))
    return dst


def test_06a_empty_pixel_frames_are_refused(tmp_path, recs):
    path = tmp_path / "px0.h5"
    with h5py.File(recs["short"], "r") as f, h5py.File(path, "w") as g:
        for k in f:
            g[k] = f[k][()] if k != "pixels" else np.zeros((len(f["pixels"]), 0, 0, 3), np.uint8)
    rc, _, err = cli(["smooth", path, "-o", tmp_path / "o.h5", "--window", "4", "--quiet"])
    one_line_error(rc, err, "pixels", path, command="smooth")
    with pytest.raises(JlawError, match="pixels"):
        Recording.open(path)


@pytest.mark.parametrize("value", [0, "five", None, 2.5], ids=["zero", "five", "null", "fraction"])
def test_06b_checkpoint_meta_frameskip_is_validated(tmp_path, recs, ckpt_copy, value):
    # 0 and "five" are the cases; null and 2.5 are further ones found while writing this test
    _ckpt_with_frameskip(ckpt_copy, value)
    rc, _, err = cli(
        ["smooth", recs["short"], "-o", tmp_path / "o.h5", "--window", "4", "--quiet", "--checkpoint", ckpt_copy]
    )
    line = one_line_error(rc, err, "frameskip", command="smooth")
    assert "ckpt" in line and "actions have" not in line


def test_06c_record_negative_seed_is_refused(tmp_path):
    out = tmp_path / "r.h5"
    rc, _, err = cli(
        ["record", "pusht", "-o", out, "--episodes", "1", "--steps", "3", "--state-only", "--quiet", "--seed", "-1"]
    )
    one_line_error(rc, err, "--seed", command="record")
    assert not out.exists()


# ===================================================================================== 7. wrong blame


def test_07a_negative_mask_seed_blames_mask_seed(tmp_path, recs):
    rc, _, err = cli(
        [
            "smooth",
            recs["short"],
            "-o",
            tmp_path / "o.h5",
            "--window",
            "4",
            "--quiet",
            "--mask",
            "random:0.3",
            "--mask-seed",
            "-1",
        ]
    )
    line = one_line_error(rc, err, "--mask-seed", command="smooth")
    assert "--mask must be" not in line


def test_07b_negative_meta_frameskip_blames_the_checkpoint(tmp_path, recs, ckpt_copy):
    _ckpt_with_frameskip(ckpt_copy, -1)
    rc, _, err = cli(
        ["smooth", recs["short"], "-o", tmp_path / "o.h5", "--window", "4", "--quiet", "--checkpoint", ckpt_copy]
    )
    line = one_line_error(rc, err, "frameskip", "-1", command="smooth")
    assert "actions have" not in line and "x -10" not in line, line


def test_07c_train_latent_dim_0_names_the_option_and_prints_no_warning(tmp_path, recs):
    r = cli_subprocess(
        [
            "train",
            "pusht",
            recs["four"],
            "-o",
            tmp_path / "ck",
            "--latent-dim",
            "0",
            "--steps",
            "2",
            "--decoder-steps",
            "2",
        ]
    )
    err = r.stderr.decode()
    assert "Warning" not in err, f"a warning leaked: {err[-1500:]}"
    line = one_line_error(r.returncode, err, "--latent-dim", command="train")
    assert "lower lr" not in line and "diverged" not in line
    assert "phase 1" not in err and not (tmp_path / "ck").exists()


# ===================================================================================== 8. file modes


@pytest.mark.parametrize("mask", [0o022, 0o002], ids=["umask022", "umask002"])
def test_08_outputs_follow_the_umask(tmp_path, recs, umask, mask):
    umask(mask)
    want = 0o666 & ~mask
    files = {}
    # record
    files["record"] = tmp_path / "rec.h5"
    assert (
        cli(["record", "pusht", "-o", files["record"], "--episodes", "1", "--steps", "3", "--state-only", "--quiet"])[0]
        == 0
    )
    # smooth
    files["smooth"] = tmp_path / "smooth.h5"
    assert cli(["smooth", recs["short"], "-o", files["smooth"], "--window", "4", "--episodes", "0", "--quiet"])[0] == 0
    # posegraph: a new file, and over an existing 0644 file
    files["posegraph"] = tmp_path / "pg.g2o"
    assert cli(["posegraph", g2o_example(), "-o", files["posegraph"], "-q"])[0] == 0
    old = tmp_path / "old.g2o"
    old.write_text("old\n")
    os.chmod(old, 0o644)
    assert cli(["posegraph", g2o_example(), "-o", old, "-q"])[0] == 0
    # the public writer
    files["write_recording"] = write_recording(tmp_path / "w.h5", [{"action": np.zeros((3, 2))}])
    got = {k: oct(mode(p)) for k, p in files.items()}
    assert got == {k: oct(want) for k in files}, f"umask {oct(mask)}: modes {got}, expected {oct(want)}"
    assert mode(old) in (0o644, want), f"overwriting a 0644 file made it {oct(mode(old))}"


# ===================================================================================== 9. outputs checked first


def test_09a_train_onto_its_input_is_refused_before_training(tmp_path, recs):
    src = tmp_path / "in.h5"
    shutil.copy(recs["four"], src)
    before = sha(src)
    rc, _, err = cli(["train", "pusht", src, "-o", src, "--force", "--steps", "2", "--decoder-steps", "2"], deadline=30)
    assert sha(src) == before
    assert rc == 2 and "phase 1" not in err, f"the output was checked only after training: {err[-600:]!r}"
    one_line_error(rc, err, src, command="train")


def test_09a_train_refuses_a_foreign_directory_first_and_writes_a_checkpoint(tmp_path, recs):
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.txt").write_text("keep me")
    tiny = ["--steps", "2", "--decoder-steps", "2", "--batch-size", "4", "--latent-dim", "20", "--image-size", "16"]
    rc, _, err = cli(["train", "pusht", recs["four"], "-o", foreign, "--force", *tiny], deadline=30)
    assert "phase 1" not in err, f"the output was checked only after training: {err[-600:]!r}"
    one_line_error(rc, err, "not a jlaw checkpoint directory", command="train")
    assert (foreign / "todo.txt").read_text() == "keep me"
    rc, out, err = cli(["train", "pusht", recs["four"], "-o", tmp_path / "ck", "--quiet", *tiny])
    assert rc == 0, err
    assert load_checkpoint(tmp_path / "ck").meta["frameskip"] == 5


def test_09b_smooth_onto_a_directory_is_refused_before_any_window(tmp_path, recs):
    out = tmp_path / "dir.h5"
    out.mkdir()
    rc, _, err = cli(["smooth", recs["short"], "-o", out, "--force", "--window", "4", "--episodes", "0"], deadline=30)
    assert out.is_dir() and not any(out.iterdir())
    assert rc == 2 and not Path(str(out) + ".partial").exists(), f"rc {rc}, a sidecar left behind"
    assert "encoding" not in err and "smoothing" not in err, (
        f"the output was checked only after the work: {err[-600:]!r}"
    )
    one_line_error(rc, err, out.name, command="smooth")


def test_09c_demo_json_onto_a_directory_is_refused_before_the_run(tmp_path):
    target = tmp_path / "existing"
    target.mkdir()
    rc, out, err = cli(
        ["demo", "--synthetic", "--steps", "40", "--rounds", "1", "--latent-dim", "1", "--quiet", "--json", target],
        deadline=15,
    )
    one_line_error(rc, err, target.name, command="demo")
    assert "latent RMSE" not in out, "the --json target was checked only after the run"


# ===================================================================================== 10. concurrent runs


def test_10_second_smooth_on_the_same_output_is_refused_naming_the_pid(tmp_path, recs):
    out = tmp_path / "out.h5"
    argv = ["smooth", recs["long"], "-o", out, "--window", "4", "--quiet", "--episodes", "0,1"]
    first = start_cli(argv)
    sidecar = Path(str(out) + ".partial")
    try:
        wait_for_windows(first, sidecar, 1)
        first.send_signal(signal.SIGSTOP)  # still running (holding its output), but not racing this test
        n_before = len(finished_windows(sidecar))
        for extra in ([], ["--resume"]):
            rc, _, err = cli([*argv, *extra], deadline=60)
            one_line_error(rc, err, "another jlaw smooth", out.name, f"pid {first.pid}", command="smooth")
            assert sidecar.is_dir() and len(finished_windows(sidecar)) == n_before  # the first run's work is kept
            assert not out.exists()
    finally:
        kill(first)


# ===================================================================================== 11. non-finite solves


def _scaled_information(tmp_path, info: str, move_vertex: bool) -> Path:
    text = (
        g2o_example()
        .read_text()
        .replace("1.000000 0.000000 0.000000 1.000000 0.000000 1.000000", f"{info} 0 0 {info} 0 {info}")
    )
    if move_vertex:  # a vertex far from its edges: the squared residuals overflow to inf
        text = (
            "\n".join("VERTEX_SE2 3 -10 5 0.5" if ln.startswith("VERTEX_SE2 3 ") else ln for ln in text.splitlines())
            + "\n"
        )
    p = tmp_path / f"info_{info}.g2o"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "info, move_vertex", [("1e300", False), ("1e308", True)], ids=["no-step-possible", "infinite-error"]
)
def test_11_posegraph_fails_on_a_non_finite_or_stuck_solve(tmp_path, info, move_vertex):
    src = _scaled_information(tmp_path, info, move_vertex)
    out = tmp_path / "out.g2o"
    rc, stdout, err = cli(["posegraph", src, "-o", out, "-q"])
    one_line_error(rc, err, src, command="posegraph")
    assert not out.exists(), "an output was written for a failed solve"
    assert "(converged)" not in stdout


# ===================================================================================== 12. minor


def test_12a_posegraph_reads_a_pipe(tmp_path):
    src = g2o_example()
    rc, ref, _ = cli(["posegraph", src, "-q"])
    assert rc == 0
    r = cli_subprocess(["posegraph", "/dev/stdin", "-q"], input=src.read_bytes())
    assert r.returncode == 0, r.stderr.decode()
    final = [ln for ln in ref.splitlines() if ln.startswith("final error")]
    assert final and final[0] in r.stdout.decode()


def test_12b_integer_tensor_in_weights_is_refused_or_converted_with_a_warning(ckpt_copy):
    import torch
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(ckpt_copy / "weights.safetensors"))
    name = next(k for k in sorted(tensors) if k.startswith("predictor.") and tensors[k].is_floating_point())
    tensors[name] = tensors[name].round().to(torch.int32)
    save_file(tensors, str(ckpt_copy / "weights.safetensors"), metadata={"format": "jlaw-checkpoint"})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            load_checkpoint(ckpt_copy)
        except JlawError as exc:
            assert name in str(exc) and "int32" in str(exc)
            return
    assert any(name in str(w.message) for w in caught), (
        f"an int32 tensor {name!r} was accepted silently (warnings: {[str(w.message) for w in caught]})"
    )


def test_12c_quiet_smooth_prints_nothing(tmp_path, recs):
    # the issue saw torch's "non-writable NumPy array" UserWarning despite --quiet; not reproduced on this
    # machine by smooth / train / demo (see FIXES.md): this guards the promise of --quiet itself
    r = cli_subprocess(
        [
            "smooth",
            recs["short"],
            "-o",
            tmp_path / "o.h5",
            "--window",
            "4",
            "--episodes",
            "0",
            "--quiet",
            "--mask",
            "random:0.5",
            "--coupling",
            "--loops",
            "state",
        ]
    )
    assert r.returncode == 0 and r.stderr.decode() == "", r.stderr.decode()[-1500:]


def test_12d_not_safetensors_message_says_it_once(ckpt_copy):
    (ckpt_copy / "weights.safetensors").write_bytes(b"hello, this is no tensor file at all")
    with pytest.raises(JlawError) as info:
        load_checkpoint(ckpt_copy)
    msg = str(info.value)
    assert "weights.safetensors" in msg
    assert (
        "not a safetensors file, not safetensors" not in msg
        and msg.count("not safetensors") + msg.count("not a safetensors") <= 1
    ), msg
