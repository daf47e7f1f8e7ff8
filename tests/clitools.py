"""Helpers of the tests that drive the real ``jlaw`` command (in this process or in a subprocess).

- ``cli(argv, deadline=)``: ``jlaw_gtsam.cli.main`` in this process with captured output; with a deadline a
  run still working then is stopped by ``Overtime`` (a ``BaseException`` the CLI's handlers let through), so a
  test of "checked before the work" fails in seconds while the work still comes first;
- ``cli_subprocess`` / ``start_cli``: ``python -m jlaw_gtsam.cli`` in a fresh process (a crash is a negative
  return code); the subprocess imports the same ``jlaw_gtsam`` as this process (``SUB_ENV``), so a test run
  against a copy of the package (``PYTHONPATH=COPY pytest ...``) tests that copy everywhere;
- ``interrupted_smooth``: a real ``jlaw smooth`` SIGKILLed once N windows are finished;
- ``one_line_error``: exit 2 and one ``jlaw CMD: error: ...`` line naming what it must name;
- ``cut_sample``: small recordings cut from the shipped sample;
- ``experiment_script``: a standalone research script of ``experiments/`` imported as a module.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jlaw_gtsam
from jlaw_gtsam.cli import main
from jlaw_gtsam.data.recording import Recording, write_recording

PKG = Path(jlaw_gtsam.__file__).resolve().parent
SAMPLE = PKG / "assets" / "pusht_sample.h5"
CKPT = PKG / "assets" / "pusht_ckpt"
EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
#: the environment of every subprocess: one thread, and the same jlaw_gtsam this process imported
SUB_ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONPATH": os.pathsep.join([str(PKG.parent), *filter(None, [os.environ.get("PYTHONPATH")])]),
}


class Overtime(BaseException):
    """Raised by the alarm of ``cli(..., deadline=)``: a BaseException, so the CLI's handlers let it through."""


def cli(argv, deadline: float | None = None) -> tuple[int, str, str]:
    """Run ``jlaw ARGV`` in this process; returns (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    old = None
    if deadline is not None:

        def _alarm(signum, frame):
            raise Overtime(f"jlaw {' '.join(map(str, argv))} was still working after {deadline} s")

        old = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, deadline)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main([str(a) for a in argv])
    finally:
        if deadline is not None:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
    return rc, out.getvalue(), err.getvalue()


def cli_subprocess(argv, *, input: bytes | None = None, timeout: float = 180) -> subprocess.CompletedProcess:
    """Run ``python -m jlaw_gtsam.cli ARGV`` in a fresh process (a crash shows as a negative return code)."""
    return subprocess.run(
        [sys.executable, "-m", "jlaw_gtsam.cli", *map(str, argv)],
        input=input,
        capture_output=True,
        timeout=timeout,
        env=SUB_ENV,
    )


def start_cli(argv) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "jlaw_gtsam.cli", *map(str, argv)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=SUB_ENV,
    )


def finished_windows(sidecar: Path) -> list[Path]:
    return sorted(p for p in Path(sidecar).glob("w*.npz") if not p.name.endswith(".tmp.npz"))


def wait_for_windows(proc: subprocess.Popen, sidecar: Path, count: int, timeout: float = 180) -> None:
    """Poll until ``count`` windows of a running `jlaw smooth` are finished in its sidecar."""
    t0 = time.monotonic()
    while len(finished_windows(sidecar)) < count:
        if proc.poll() is not None:
            raise AssertionError(
                f"jlaw smooth ended (rc {proc.returncode}) before {count} windows were finished: "
                f"{proc.stderr.read().decode()[-2000:]}"
            )
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"jlaw smooth finished fewer than {count} windows in {timeout} s")
        time.sleep(0.01)


def kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
    proc.wait()
    if proc.stderr is not None:
        proc.stderr.close()


def interrupted_smooth(recording, out, extra=(), windows: int = 3) -> Path:
    """A `jlaw smooth` killed (SIGKILL) once ``windows`` windows are finished; returns its sidecar."""
    sidecar = Path(str(out) + ".partial")
    proc = start_cli(["smooth", recording, "-o", out, "--window", "4", "--quiet", *extra])
    try:
        wait_for_windows(proc, sidecar, windows)
    finally:
        kill(proc)
    assert not Path(out).exists(), "the interrupted run must not have finished"
    return sidecar


def one_line_error(rc, err, *needles, command=None) -> str:
    """Exit status 2 and exactly one line ``jlaw CMD: error: ...`` containing every needle; returns the line."""
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2, f"exit status {rc}, expected 2; stderr: {err[-1500:]!r}"
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}: {err[-1500:]!r}"
    assert "error:" in lines[0] and "internal error" not in lines[0] and "Traceback" not in err, lines[0]
    if command:
        assert lines[0].startswith(f"jlaw {command}: error: "), lines[0]
    for n in needles:
        assert str(n) in lines[0], f"{n!r} not named in {lines[0]!r}"
    return lines[0]


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def cut_sample(path, episodes, steps) -> Path:
    """The first ``steps`` steps of the given episodes of the shipped sample, as a new recording."""
    with Recording.open(SAMPLE) as rec:
        eps = [{k: v[:steps] for k, v in rec.episode(e).items()} for e in episodes]
    return write_recording(path, eps)


def g2o_example(name: str = "noisyToyGraph.txt") -> Path:
    import gtsam

    return Path(gtsam.findExampleDataFile(name))


def mode(path) -> int:
    return os.stat(path).st_mode & 0o777


def experiment_script(name: str):
    """``experiments/<name>.py`` as a module: the world-model diagnostics are scripts, not a package."""
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
