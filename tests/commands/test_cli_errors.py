"""Every command: bad input is one line on stderr with exit status 2, no traceback unless --debug."""

import pytest

from jlaw_gtsam.cli import main


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["posegraph", "/nonexistent/graph.g2o"], "no such file"),
        (["experiment", "no-such-experiment"], "unknown experiment"),
        (["experiment", "robustness", "--quick", "--recording", __file__], "takes no --recording"),
        (["experiment", "pusht-table1", "--recording", "/nonexistent/rec.h5"], "no such file"),
        (["experiment", "pusht-table3", "--checkpoint", "/nonexistent/ckpt"], "no such directory"),
        (["experiment", "pusht-table3", "--max-test", "0"], "--max-test must be at least 1"),
        (["experiment", "robustness", "--quick", "--max-val", "5"], "takes no --max-val"),
        (["docs", "--root", "/nonexistent"], "no docs/ directory"),
    ],
)
def test_bad_input_is_one_line_exit_2(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_debug_shows_the_traceback():
    from jlaw_gtsam.core.errors import JlawError

    with pytest.raises(JlawError):
        main(["--debug", "experiment", "no-such-experiment"])


def test_unreadable_output_directory_is_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["experiment", "robustness", "--quick", "-o", str(blocker)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_argparse_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["posegraph", "--max-iterations", "many"])
    assert exc.value.code == 2
