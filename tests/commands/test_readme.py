"""The README's example is executed, so it cannot rot; its printed report must show a real solve."""

import contextlib
import io
import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[2] / "README.md"


def _python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_example_runs_and_solves():
    blocks = _python_blocks()
    assert blocks, "README has no python example"
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], str(README), "exec"), ns)
    report, alt_report, graph, result = ns["report"], ns["alt_report"], ns["graph"], ns["result"]
    # the solve really lowered the objective and its report is consistent with GTSAM's own error
    assert report.final_error < 0.5 * report.initial_error
    assert np.isclose(report.final_error, graph.error(result), rtol=1e-9)
    assert np.isclose(sum(report.terms.values()), report.final_error, rtol=1e-9)
    assert set(report.terms) >= {"obs", "pred", "mot", "couple", "loop", "loop_x", "lmk"}
    assert alt_report.final_error < alt_report.initial_error
    assert "x4 =" in out.getvalue()


def test_readme_names_the_commands_ci_runs():
    text = README.read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    assert "jlaw demo" in text and "python -m pytest" in text
    assert "python -m pytest" in ci
