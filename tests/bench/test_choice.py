"""The solver-choice benchmark: its graphs have the pipelines' structure, and it times like with like."""

from __future__ import annotations

import gtsam
import pytest

from jlaw_gtsam.bench.choice import format_cases, synthetic_graphs, time_choice
from jlaw_gtsam.core.keys import key_char
from jlaw_gtsam.solvers.lm import LMParams, optimize


def test_synthetic_graphs_have_loops_and_landmarks_and_both_solvers_take_the_same_step():
    graphs = synthetic_graphs(T=60, D=4)
    assert len(graphs) == 2
    kind, g, v = graphs[1]
    chars = [sorted({key_char(k) for k in g.at(i).keys()}) for i in range(g.size())]
    between = [tuple(gtsam.Symbol(k).index() for k in g.at(i).keys()) for i in range(g.size()) if chars[i] == ["x"]]
    loops = [b for b in between if len(b) == 2 and abs(b[1] - b[0]) > 1]  # not odometry
    assert any(c == ["m", "z"] for c in chars) and len(loops) >= 3
    errs = []
    for solver in ("gtsam", "chain"):
        _, rep = optimize(g, v, LMParams(max_iterations=1, linear_solver=solver), allow_unused=True)
        assert rep.details["linear_solver"] == solver
        errs.append(rep.final_error)
    assert errs[0] == pytest.approx(errs[1], rel=1e-9)
    case = time_choice(kind, g, v, repeats=1)
    assert set(case.seconds) == {"gtsam", "chain"} and case.picked in case.seconds
    assert case.ratio >= 1.0 and case.factors == g.size()
    assert kind in format_cases([case])
