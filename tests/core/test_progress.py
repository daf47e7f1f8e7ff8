"""Progress in a log: whole lines, never carriage-return redraws; a bar only on a terminal."""

from __future__ import annotations

import io

from jlaw_gtsam.core import progress as P
from tests.clitools import cli_subprocess


class _Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_log_progress_prints_a_line_per_interval_and_one_at_the_end(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(P.time, "monotonic", clock)
    out = io.StringIO()
    bar = P.progress_bar(total=100, desc="work", unit="frame", file=out)
    assert isinstance(bar, P.LogProgress)  # a StringIO is not a terminal
    for _ in range(100):
        clock.t += 0.5  # 50 s in all: a line at 10, 20, 30, 40, 50 s and one at close
        bar.update(1)
    bar.close()
    bar.close()  # closing twice prints nothing more
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 6, lines
    assert lines[0].startswith("work: 20/100 frame (20 %)")
    assert lines[-1].startswith("work: 100/100 frame (100 %)")
    assert "2 frame/s" in lines[-1]


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_iteration_counts_a_terminal_gets_a_bar_and_disabled_prints_nothing():
    out = io.StringIO()
    assert list(P.progress_bar(range(7), desc="it", file=out)) == list(range(7))
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("it: 7/7 it (100 %)"), lines
    quiet = io.StringIO()
    bar = P.progress_bar(total=3, file=quiet, enabled=False)
    bar.update(3)
    bar.close()
    assert quiet.getvalue() == ""
    assert type(P.progress_bar(total=3, file=_Terminal())).__name__ == "tqdm"


def test_a_command_with_stderr_in_a_pipe_writes_no_redraws(tmp_path):
    r = cli_subprocess(["scenes", "generate", "-o", str(tmp_path / "s"), "--frames", "40", "--size", "32"])
    assert r.returncode == 0, r.stderr
    err = r.stderr.decode() if isinstance(r.stderr, bytes) else r.stderr
    assert "\r" not in err
    done = [line for line in err.splitlines() if line.startswith("rendering:") and "frame (100 %)" in line]
    assert len(done) == 1, err
