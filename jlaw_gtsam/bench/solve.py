"""One LM solve of the same problem by every method, timed in the same process.

Methods (the issue's letters):

- ``a``: `jlaw_gtsam.optimize` with its default ``linear_solver="auto"``
  (batched torch linearization; the cost model of `jlaw_gtsam.linear.cost`
  picks the block-tridiagonal chain solve or GTSAM's);
- ``a_chain``: the same with ``linear_solver="chain"`` forced;
- ``a_gtsam``: `jlaw_gtsam.optimize` with GTSAM's linear solver forced;
- ``b``: ``gtsam.LevenbergMarquardtOptimizer`` over the same CustomFactors
  (one Python callback per factor, each receiving a copy of the Values);
- ``c``: ``gtsam.LevenbergMarquardtOptimizer`` over the same sparsity built
  from native factors (the floor);
- ``d``: torch L-BFGS (strong Wolfe) run until it reaches (a)'s objective;
- ``e``: Theseus 0.2.3 LM (CHOLMOD, ``vmap(jacrev)``) on the same objective
  (`jlaw_gtsam.bench.theseus`; latent chains only), when Theseus is installed
  (the ``[peers]`` extra).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from jlaw_gtsam.bench import theseus
from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.bench.timing import interleaved
from jlaw_gtsam.solvers.baselines import lbfgs
from jlaw_gtsam.solvers.lm import LMParams, optimize

METHOD_LABELS = {
    "a": "jlaw optimize (linear_solver=auto)",
    "a_gtsam": "jlaw optimize (GTSAM solve)",
    "a_chain": "jlaw optimize (chain solve)",
    "b": "GTSAM LM over CustomFactors",
    "c": "GTSAM LM, native factors (floor)",
    "d": "torch L-BFGS to (a)'s objective",
    "e": "Theseus 0.2.3 LM (CHOLMOD, vmap autodiff)",
}

#: relative slack on (a)'s objective that counts as "reached" for L-BFGS (LM itself stops at 1e-5 relative)
LBFGS_TARGET_SLACK = 1e-6

THESEUS_NOTE = "not installed, not measured: " + theseus.INSTALL_HINT


@dataclass
class SolveRow:
    case: str
    method: str
    seconds: float  # median wall-clock seconds of one solve (extrapolated when ``extrapolated``)
    runs: list[float] = field(default_factory=list)
    iterations: int | None = None
    initial_error: float | None = None
    final_error: float | None = None
    objective: str = "learned"  # the graph whose objective final_error is: "learned" or "native"
    extrapolated: bool = False
    reached: bool | None = None  # L-BFGS: reached (a)'s objective
    note: str = ""
    cpu_seconds: float = float("nan")  # median CPU seconds of one solve (measured runs only)

    @property
    def label(self) -> str:
        return METHOD_LABELS[self.method]

    @property
    def seconds_per_iteration(self) -> float | None:
        return self.seconds / self.iterations if self.iterations else None


@dataclass
class SolveCase:
    spec: ChainSpec
    rows: dict[str, SolveRow]

    def ratio(self, num: str, den: str) -> float | None:
        a, b = self.rows.get(num), self.rows.get(den)
        if a is None or b is None or not np.isfinite(a.seconds) or not np.isfinite(b.seconds) or b.seconds <= 0:
            return None
        return a.seconds / b.seconds

    def cpu_ratio(self, num: str, den: str) -> float | None:
        a, b = self.rows.get(num), self.rows.get(den)
        if a is None or b is None or not np.isfinite(a.cpu_seconds) or not np.isfinite(b.cpu_seconds):
            return None
        if a.extrapolated or b.extrapolated or b.cpu_seconds <= 0:
            return None
        return a.cpu_seconds / b.cpu_seconds

    def ratio_per_iteration(self, num: str, den: str) -> float | None:
        a, b = self.rows.get(num), self.rows.get(den)
        if a is None or b is None or not a.seconds_per_iteration or not b.seconds_per_iteration:
            return None
        return a.seconds_per_iteration / b.seconds_per_iteration


def theseus_available() -> bool:
    return theseus.available()


def _gtsam_lm(graph, initial, max_iterations: int | None):
    params = gtsam.LevenbergMarquardtParams()
    if max_iterations is not None:
        params.setMaxIterations(int(max_iterations))
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = opt.optimize()
    return result, int(opt.iterations())


def bench_solve(
    spec: ChainSpec,
    methods=("a", "a_gtsam", "b", "c", "d", "e"),
    repeats: int = 3,
    budget_s: float = 60.0,
    b_max_iterations: int | None = None,
    lbfgs_max_iterations: int = 500,
) -> SolveCase:
    """Time every method on the problem ``spec``; each figure a median over ``repeats`` interleaved rounds.

    ``b_max_iterations`` caps GTSAM's LM over CustomFactors; its time is then
    extrapolated to (a)'s iteration count (the two run the same LM iteration on
    the same graph, so their iteration counts agree when both run to the end,
    which the table shows at the sizes where (b) runs in full). Any method whose
    first run exceeds ``budget_s`` is not repeated.
    """
    problem = make_problem(spec)
    graph, native, initial = problem.learned_graph(), problem.native_graph(), problem.initial
    auto = LMParams(linear_solver="auto")
    case = spec.name
    # an untimed run of (a): warms this size up and gives L-BFGS its target
    _, ref = optimize(graph, initial, auto)
    target = ref.final_error * (1 + LBFGS_TARGET_SLACK)
    fns = {}
    if "a" in methods:
        fns["a"] = lambda: optimize(graph, initial, auto)
    if "a_gtsam" in methods:
        fns["a_gtsam"] = lambda: optimize(graph, initial, LMParams(linear_solver="gtsam"))
    if "a_chain" in methods:
        fns["a_chain"] = lambda: optimize(graph, initial, LMParams(linear_solver="chain"))
    if "c" in methods:
        fns["c"] = lambda: _gtsam_lm(native, initial, None)
    if "b" in methods:
        fns["b"] = lambda: _gtsam_lm(graph, initial, b_max_iterations)
    if "d" in methods:
        fns["d"] = lambda: lbfgs(graph, initial, max_iterations=lbfgs_max_iterations, target_error=target)
    th_chain = None
    if "e" in methods and theseus_available() and not spec.poses:
        th_chain = theseus.TheseusChain(problem)
        th_chain.solve()  # warm-up: its first vectorization and CHOLMOD's symbolic analysis stay untimed
        fns["e"] = th_chain.solve
    timings = interleaved(fns, repeats, budget_s=budget_s)
    rows: dict[str, SolveRow] = {}
    init_err = float(graph.error(initial))
    case_rows = rows
    for m in ("a", "a_gtsam", "a_chain"):
        if m in timings:
            t = timings[m]
            _, rep = t.result
            rows[m] = SolveRow(
                case,
                m,
                t.median,
                t.runs,
                rep.iterations,
                rep.initial_error,
                rep.final_error,
                note=f"linear solver: {rep.details.get('linear_solver', 'gtsam')}",
            )
    if "c" in timings:
        t = timings["c"]
        est, its = t.result
        rows["c"] = SolveRow(
            case,
            "c",
            t.median,
            t.runs,
            its,
            float(native.error(initial)),
            float(native.error(est)),
            objective="native",
            note="BetweenFactorVector in place of the MLP transition"
            + ("; pose-latent coupling as priors" if spec.poses else ""),
        )
    if "b" in timings:
        t = timings["b"]
        est, its = t.result
        row = SolveRow(case, "b", t.median, t.runs, its, init_err, float(graph.error(est)))
        a_its = ref.iterations
        if b_max_iterations is not None and its < a_its:
            row.seconds = t.median / its * a_its
            row.extrapolated = True
            row.note = f"EXTRAPOLATED: {its} of {a_its} iterations timed ({t.median:.3g} s), scaled by {a_its}/{its}"
            row.final_error = None
        rows["b"] = row
    if "d" in timings:
        t = timings["d"]
        _, rep = t.result
        reached = rep.final_error <= target
        rows["d"] = SolveRow(
            case,
            "d",
            t.median,
            t.runs,
            rep.iterations,
            rep.initial_error,
            rep.final_error,
            reached=reached,
            note=(
                f"{rep.details.get('evaluations')} evaluations; "
                + ("reached" if reached else f"stopped at {lbfgs_max_iterations} iterations without reaching")
                + f" (a)'s objective (+{LBFGS_TARGET_SLACK:g} rel.)"
            ),
        )
    if "e" in timings:
        t = timings["e"]
        its, status = t.result
        rows["e"] = SolveRow(
            case,
            "e",
            t.median,
            t.runs,
            its,
            init_err,
            float(graph.error(th_chain.solution())),
            note=f"status {status}; fixed damping 1e-3 (Theseus's CHOLMOD LM has no adaptive damping); "
            "scored by GTSAM's graph.error",
        )
    elif "e" in methods:
        rows["e"] = SolveRow(case, "e", float("nan"), note=THESEUS_NOTE if not spec.poses else "latent chains only")
    for m, row in case_rows.items():
        if m in timings:
            row.cpu_seconds = timings[m].cpu_median
    return SolveCase(spec, rows)
