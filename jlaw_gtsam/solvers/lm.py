"""Batch Levenberg-Marquardt over batched linearizations.

The same iteration as ``gtsam.LevenbergMarquardtOptimizer`` with its default
parameters (identity damping ``lambda * I`` added as prior factors, lambda
divided / multiplied by 10 on success / failure, model-fidelity acceptance,
relative and absolute error tolerances of 1e-5), but each linearization is
one batched evaluation per network instead of one Python callback per
factor. Two linear solvers give the same steps to rounding: GTSAM's
(multifrontal Cholesky, COLAMD order computed once) and the block-tridiagonal
Cholesky of `jlaw_gtsam.linear.chain` (stages by key index with a border for
loop closures and landmarks, or by breadth-first levels), which sums the
normal equations in batch and keeps identity blocks diagonal. The default,
``linear_solver="auto"``, picks the cheaper by a cost model measured on the
benchmark machine (`jlaw_gtsam.linear.cost`) where both are cheap by that
model; elsewhere its first iteration times both (the chain path under a
deadline of GTSAM's time, so a wrong guess costs at most one GTSAM
iteration) and keeps the faster, remembered per graph structure for the
rest of the process (alternating rounds, windows of one shape). The model
alone was 14x off on the SE(3) trajectories of `jlaw smooth SEQ`, whose
breadth-first levels are hundreds of dimensions wide. The report says which
and why.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.linear.chain import ChainSystem, OverDeadline
from jlaw_gtsam.linear.cost import SolverChoice, chain_seconds, choose_solver
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.solvers.checks import check_constrained, check_unused
from jlaw_gtsam.solvers.report import SolveReport

Progress = Callable[[int, float, float], None]


@dataclass
class LMParams:
    max_iterations: int = 100
    relative_tolerance: float = 1e-5
    absolute_tolerance: float = 1e-5
    error_tolerance: float = 0.0
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_upper_bound: float = 1e5
    lambda_lower_bound: float = 0.0
    min_model_fidelity: float = 1e-3
    #: "auto" (default: the cheaper of the two, by the cost model of `jlaw_gtsam.linear.cost` where both are
    #: cheap, else by timing both in the first iteration; see the module docstring),
    #: "gtsam" (GTSAM's multifrontal solve) or "chain" (block-tridiagonal Cholesky with a border, in the
    #: cheapest chain layout of the graph)
    linear_solver: str = "auto"

    def validate(self) -> LMParams:
        if int(self.max_iterations) < 0:
            raise JlawError(f"max_iterations must be >= 0, got {self.max_iterations}")
        for name in ("relative_tolerance", "absolute_tolerance", "lambda_initial", "lambda_upper_bound"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise JlawError(f"{name} must be a non-negative number, got {v}")
        if self.lambda_factor <= 1:
            raise JlawError(f"lambda_factor must be > 1, got {self.lambda_factor}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise JlawError(f"linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, got {self.linear_solver!r}")
        return self


LINEAR_SOLVERS = ("gtsam", "chain", "auto")


def _check_initial(initial):
    if not isinstance(initial, gtsam.Values):
        raise JlawError(f"initial must be a gtsam.Values, got {type(initial).__name__}")


def damping_graph(keys_dims: list[tuple[int, int]], lam: float) -> gtsam.GaussianFactorGraph:
    damp = gtsam.GaussianFactorGraph()
    s = np.sqrt(lam)
    units: dict[int, gtsam.noiseModel.Base] = {}
    for key, d in keys_dims:
        unit = units.get(d) or units.setdefault(d, gtsam.noiseModel.Unit.Create(d))
        damp.add(gtsam.JacobianFactor(key, s * np.eye(d), np.zeros(d), unit))
    return damp


class _GtsamSteps:
    """Damped steps by GTSAM's multifrontal solver (COLAMD order computed once per solve)."""

    name = "gtsam"

    def __init__(self, lin: BatchLinearizer, keys_dims):
        self.lin, self.keys_dims = lin, keys_dims
        self.ordering = None
        self._damping: dict[float, gtsam.GaussianFactorGraph] = {}  # lambda takes few values: build each once

    def linearize(self, values):
        self.linear = self.lin.linearize(values)
        self.old_linear_error = self.linear.error(values.zeroVectors())

    def step(self, lam):
        """(delta, predicted decrease) for damping lam."""
        damp = self._damping.get(lam)
        if damp is None:
            damp = self._damping[lam] = damping_graph(self.keys_dims, lam)
        damped = gtsam.GaussianFactorGraph()
        damped.push_back(self.linear)
        damped.push_back(damp)
        if self.ordering is None:
            self.ordering = gtsam.Ordering.ColamdGaussianFactorGraph(damped)
        delta = damped.optimize(self.ordering)
        return delta, self.old_linear_error - self.linear.error(delta)


class _ChainSteps:
    """Damped steps by the block-tridiagonal (plus border) Cholesky of `ChainSystem`."""

    name = "chain"

    def __init__(self, system: ChainSystem):
        self.system = system

    def linearize(self, values, deadline: float | None = None):
        self.eq = self.system.assemble(values, deadline)
        self.old_linear_error = self.eq.half_bb

    def step(self, lam, deadline: float | None = None):
        try:
            x = self.system.solve(self.eq, lam, deadline)
        except np.linalg.LinAlgError:
            return None, -np.inf  # not positive definite at this damping: rejected, lambda grows (as in GTSAM)
        return self.system.vector_values(x), self.eq.decrease_from_solution(x, lam)


#: below this modelled time per iteration for both solvers, ``"auto"`` takes the model's pick untimed (small
#: graphs such as PushT windows, where the model was fitted and a wrong pick costs milliseconds)
TRIAL_ABOVE_S = 0.02
#: ``"auto"``'s measured pick per graph structure (see `structure_key`), kept for the process
_MEASURED: dict[tuple, str] = {}


def forget_measured_choices() -> None:
    """Empty the per-structure cache of timed choices (benchmarks: time auto as in a fresh process)."""
    _MEASURED.clear()


def structure_key(lin: BatchLinearizer, keys_dims) -> tuple:
    """What the cost of either solver depends on: variables, and each factor's kind and keys."""
    learned = tuple((type(g.records[0]).__name__, tuple(tuple(r.keys) for r in g.records)) for g in lin.groups)
    native = tuple(
        (type(f).__name__, tuple(f.keys())) for f in (lin.native.at(i) for i in range(lin.native.size())) if f
    )
    return (tuple(keys_dims), learned, native)


class _TrialSteps:
    """``"auto"`` where a wrong pick would cost: the first step runs GTSAM's solver, then the chain path with a
    deadline of GTSAM's time (linearization and solve), and keeps the faster for the rest of the solve (and for
    every later solve of the same structure in this process). Both give the same step to rounding."""

    def __init__(self, gtsam_steps: _GtsamSteps, chain_steps: _ChainSteps, key: tuple):
        self.g, self.c, self.key = gtsam_steps, chain_steps, key
        self.active = None
        self.name = "gtsam"
        self.measured: tuple[float, float | None] | None = None

    def linearize(self, values):
        if self.active is not None:
            self.active.linearize(values)
            self.old_linear_error = self.active.old_linear_error
            return
        self._values = values
        t0 = time.perf_counter()
        self.g.linearize(values)
        self._g_lin = time.perf_counter() - t0
        self.old_linear_error = self.g.old_linear_error

    def step(self, lam):
        if self.active is not None:
            return self.active.step(lam)
        t0 = time.perf_counter()
        out_g = self.g.step(lam)
        t_g = self._g_lin + time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            self.c.linearize(self._values, deadline=t0 + t_g)
            out_c = self.c.step(lam, deadline=t0 + t_g)
            t_c = time.perf_counter() - t0
        except OverDeadline:
            out_c, t_c = None, None
        use_chain = t_c is not None and t_c < t_g and out_c[0] is not None
        self.active = self.c if use_chain else self.g
        self.name = self.active.name
        self.measured = (t_g, t_c)
        _MEASURED[self.key] = self.name
        del self._values
        if use_chain:
            self.old_linear_error = self.c.old_linear_error
            return out_c
        return out_g

    def describe(self, choice) -> str:
        if self.measured is None:
            return choice.describe() + "; not timed (no iteration ran)"
        t_g, t_c = self.measured
        chain = f"> {t_g * 1e3:.1f} (stopped)" if t_c is None else f"{t_c * 1e3:.1f}"
        return (
            f"{self.name} (measured ms in the first iteration: gtsam {t_g * 1e3:.1f}, chain {chain}; "
            f"modelled: chain {choice.chain_s * 1e3:.1f}, gtsam {choice.gtsam_s * 1e3:.1f})"
        )


def _stepper(lin, values, keys_dims, solver):
    """The linear solver: GTSAM's, or the chain solve (forced, or for "auto" chosen by the cost model where it
    is cheap either way, else by timing both once per graph structure)."""
    if solver == "gtsam":
        return _GtsamSteps(lin, keys_dims), None
    key = structure_key(lin, keys_dims) if solver == "auto" else None
    if _MEASURED.get(key) == "gtsam":  # measured on an earlier solve of this structure: no layout search
        return _GtsamSteps(lin, keys_dims), SolverChoice(None, float("nan"), float("nan"), measured="gtsam")
    layouts, reason = ChainSystem.candidates(lin, values)
    if solver == "chain":
        if not layouts:
            raise JlawError(f"linear_solver='chain' needs a chain-structured graph: {reason}")
        best = min(layouts, key=lambda lay: chain_seconds(lin, lay))
        return _ChainSteps(ChainSystem(lin, best)), None
    choice = choose_solver(lin, layouts)
    if choice.chain_s is None:
        return _GtsamSteps(lin, keys_dims), choice
    best = choice.layout or min(layouts, key=lambda lay: chain_seconds(lin, lay))
    if max(choice.gtsam_s, choice.chain_s) >= TRIAL_ABOVE_S:
        if _MEASURED.get(key) is None:
            return _TrialSteps(_GtsamSteps(lin, keys_dims), _ChainSteps(ChainSystem(lin, best)), key), choice
        choice.measured = "chain"
        return _ChainSteps(ChainSystem(lin, best)), choice
    if choice.layout is None:
        return _GtsamSteps(lin, keys_dims), choice
    return _ChainSteps(ChainSystem(lin, choice.layout)), choice


def optimize(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    params: LMParams | None = None,
    terms: list[str] | None = None,
    progress: Progress | None = None,
    linearizer: BatchLinearizer | None = None,
    allow_unused: bool = False,
    check: bool = True,
) -> tuple[gtsam.Values, SolveReport]:
    """Levenberg-Marquardt on ``graph`` from ``initial``; returns (estimate, report).

    Variables in ``initial`` that no factor touches are an error (they would
    silently keep their initial values) unless ``allow_unused=True``, which
    passes them through unchanged. With ``check`` (default) groups of
    variables tied only by relative factors are reported before solving.
    ``progress(iteration, error, lambda)`` is called after each
    iteration. ``terms`` optionally labels each factor for the per-term report.
    """
    params = (params or LMParams()).validate()
    _check_initial(initial)
    t0 = time.perf_counter()
    lin = linearizer or BatchLinearizer(graph, terms)
    lin.check_values(initial)
    if check:
        check_constrained(graph)
        if not allow_unused:
            check_unused(lin.keys, initial)
    values = gtsam.Values(initial)
    graph_keys = lin.keys
    dims = values.dims()
    keys_dims = sorted((k, dims[k]) for k in graph_keys)
    extra = [k for k in values.keys() if k not in graph_keys]

    error = lin.error(values)
    initial_error = error
    if not np.isfinite(error):
        raise JlawError(f"the objective at the initial values is not finite ({error})")
    history = [error]
    lam = params.lambda_initial
    steps, choice = _stepper(lin, values, keys_dims, params.linear_solver)
    converged = error <= params.error_tolerance
    iterations = 0
    eps = np.finfo(float).eps
    while not converged and iterations < params.max_iterations:
        steps.linearize(values)
        old_linear_error = steps.old_linear_error
        accepted = stop = False
        while not accepted and not stop:
            delta, linear_change = steps.step(lam)
            if linear_change >= 0:
                for k in extra:
                    delta.insert(k, np.zeros(dims[k]))
                candidate = values.retract(delta)
                new_error = lin.error(candidate)
                cost_change = error - new_error
                if not np.isfinite(new_error):
                    accepted = False
                elif linear_change > eps * old_linear_error:
                    accepted = cost_change / linear_change > params.min_model_fidelity
                else:
                    accepted = True  # no predicted decrease: at the optimum of this linearization
                if not accepted and abs(cost_change) < params.relative_tolerance * error:
                    stop = True
            if accepted:
                lam = max(params.lambda_lower_bound, lam / params.lambda_factor)
            elif not stop:
                lam *= params.lambda_factor
                stop = lam >= params.lambda_upper_bound
        iterations += 1
        if not accepted:
            converged = True  # no step decreases the error any more (GTSAM stops here too)
            break
        values = candidate
        converged = bool(
            gtsam.checkConvergence(
                params.relative_tolerance, params.absolute_tolerance, params.error_tolerance, error, new_error
            )
        )
        error = new_error
        history.append(error)
        if progress is not None:
            progress(iterations, error, lam)
    report = SolveReport(
        method="lm",
        iterations=iterations,
        initial_error=initial_error,
        final_error=error,
        seconds=time.perf_counter() - t0,
        converged=converged,
        terms=lin.term_errors(values),
        history=history,
        details={"lambda": lam, "linear_solver": steps.name}
        | ({} if choice is None else {"solver_choice": _describe(steps, choice)}),
    )
    return values, report


def _describe(steps, choice) -> str:
    if isinstance(steps, _TrialSteps):
        return steps.describe(choice)
    if choice.measured:
        return f"{choice.measured} (measured faster on an earlier solve of the same graph structure)"
    return choice.describe()
