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
import numpy as np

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


def synthetic_graphs(
    T: int = 200, D: int = 16, seed: int = 0
) -> list[tuple[str, gtsam.NonlinearFactorGraph, gtsam.Values]]:
    """Graphs of the pipelines' three shapes from the benchmark problem generator (no model to train): a
    latent chain (a PushT window or episode), and a pose + latent trajectory with pose loops every 10
    frames back to the first lap and latent landmarks shared by every 8th frame (`jlaw smooth SEQ`: a
    border that is not small)."""
    from jlaw_gtsam.bench.problems import ChainSpec, make_problem
    from jlaw_gtsam.core.keys import M, X, Z
    from jlaw_gtsam.factors.latent import landmark_factor
    from jlaw_gtsam.factors.pose import pose_loop_factor

    out = []
    lat = make_problem(ChainSpec(T=T, D=D, seed=seed))
    out.append((f"latent chain T={T} D={D} (PushT episode shape)", lat.learned_graph(), lat.initial))
    p = make_problem(ChainSpec(T=T, D=D, seed=seed, poses=True))
    g, v = p.learned_graph(), gtsam.Values(p.initial)
    for t in range(20, T, 10):
        i = t % 20  # back to frame 0 or 10 of the first lap
        g.add(pose_loop_factor(X(i), X(t), p.truth_poses[i].between(p.truth_poses[t]), sigmas=0.05))
    marks = 0
    for t in range(0, T, 8):
        k = (t // 8) % 12
        g.add(landmark_factor(Z(t), M(k), D, sigma=1.0))
        if not v.exists(M(k)):
            v.insert(M(k), np.asarray(p.truth_z[t], float))
            marks += 1
    out.append((f"pose + latent T={T} D={D}, pose loops, {marks} landmarks (SE(3) trajectory shape)", g, v))
    return out
