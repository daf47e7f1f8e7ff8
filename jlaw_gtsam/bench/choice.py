"""Is ``linear_solver="auto"`` right on the graphs the pipelines build? Each solver timed on the same graph.

One LM iteration (linearize, the damped solve and its retries, the error at
the candidate; CPU seconds, the least of ``repeats`` runs) is timed with ``linear_solver="gtsam"``, with ``"chain"``
(skipped after one run slower than the budget) and with ``"auto"`` from an
empty choice cache, whose pick is then timed on its own. The figure that
matters is the pick's time over the fastest one's (the target is <= 1.2).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.solvers.lm import LMParams, forget_measured_choices, optimize


@dataclass
class ChoiceCase:
    kind: str  # what graph this is ("SE(3) trajectory, 600 frames", "PushT window", ...)
    factors: int
    variables: int
    seconds: dict[str, float] = field(default_factory=dict)  # solver -> seconds of one LM iteration (min of runs)
    picked: str = ""
    why: str = ""
    first_iteration_s: float = float("nan")  # auto's first iteration, trial included
    note: str = ""

    @property
    def fastest(self) -> str:
        return min(self.seconds, key=self.seconds.get)

    @property
    def ratio(self) -> float:
        """Time of auto's pick over the fastest solver's (1.0: right)."""
        return self.seconds[self.picked] / self.seconds[self.fastest]


def _one_iteration(graph, values, solver: str) -> tuple[float, dict]:
    t0 = time.process_time()  # CPU seconds: on a shared machine wall time is mostly the neighbours' load
    _, rep = optimize(graph, values, LMParams(max_iterations=1, linear_solver=solver), allow_unused=True)
    return time.process_time() - t0, rep.details


def time_choice(
    kind: str, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, repeats: int = 3, budget_s: float = 20.0
) -> ChoiceCase:
    """Time one LM iteration per solver on ``graph`` from ``values`` and what auto picks there."""
    if graph.size() == 0:
        raise JlawError(f"{kind}: the graph is empty")
    case = ChoiceCase(kind, int(graph.size()), int(values.size()))
    for solver in ("gtsam", "chain"):
        runs = []
        for _ in range(max(1, repeats)):
            try:
                s, _ = _one_iteration(graph, values, solver)
            except JlawError as exc:  # no chain layout for this graph
                case.note = f"chain: {exc}"
                break
            runs.append(s)
            if s > budget_s:
                case.note = (case.note + "; " if case.note else "") + f"{solver} run once (over {budget_s:g} s)"
                break
        if runs:
            case.seconds[solver] = min(runs)
    forget_measured_choices()  # auto from scratch, as in a fresh process
    case.first_iteration_s, details = _one_iteration(graph, values, "auto")
    case.picked = details.get("linear_solver", "")
    case.why = details.get("solver_choice", "")
    if case.picked not in case.seconds:
        raise JlawError(f"{kind}: auto picked {case.picked!r}, which was not timed")
    return case


def format_cases(cases: list[ChoiceCase]) -> str:
    lines = [
        "| graph | factors | variables | gtsam CPU s / iteration | chain CPU s / iteration "
        "| auto picked | pick / fastest |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in cases:
        g, ch = c.seconds.get("gtsam"), c.seconds.get("chain")
        lines.append(
            f"| {c.kind} | {c.factors} | {c.variables} | {'-' if g is None else f'{g:.3f}'} | "
            f"{'-' if ch is None else f'{ch:.3f}'} | {c.picked} | {c.ratio:.2f}x |"
        )
    return "\n".join(lines)
