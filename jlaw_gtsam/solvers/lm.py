"""Batch Levenberg-Marquardt over batched linearizations.

The same iteration as ``gtsam.LevenbergMarquardtOptimizer`` with its default
parameters (identity damping ``lambda * I`` added as prior factors, lambda
divided / multiplied by 10 on success / failure, model-fidelity acceptance,
relative and absolute error tolerances of 1e-5), but each linearization is
one `BatchLinearizer.linearize` call instead of one Python callback per
factor. The linear solves are GTSAM's (multifrontal Cholesky, COLAMD order
computed once).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import gtsam
import numpy as np

from jlaw_gtsam.errors import JlawError
from jlaw_gtsam.linearize import BatchLinearizer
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

    def validate(self) -> "LMParams":
        if int(self.max_iterations) < 0:
            raise JlawError(f"max_iterations must be >= 0, got {self.max_iterations}")
        for name in ("relative_tolerance", "absolute_tolerance", "lambda_initial", "lambda_upper_bound"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise JlawError(f"{name} must be a non-negative number, got {v}")
        if self.lambda_factor <= 1:
            raise JlawError(f"lambda_factor must be > 1, got {self.lambda_factor}")
        return self


def _check_initial(initial):
    if not isinstance(initial, gtsam.Values):
        raise JlawError(f"initial must be a gtsam.Values, got {type(initial).__name__}")


def _damping(keys_dims: list[tuple[int, int]], lam: float) -> gtsam.GaussianFactorGraph:
    damp = gtsam.GaussianFactorGraph()
    s = np.sqrt(lam)
    for key, d in keys_dims:
        damp.add(gtsam.JacobianFactor(key, s * np.eye(d), np.zeros(d), gtsam.noiseModel.Unit.Create(d)))
    return damp




def optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, params: LMParams | None = None,
             terms: list[str] | None = None, progress: Progress | None = None,
             linearizer: BatchLinearizer | None = None, allow_unused: bool = False,
             check: bool = True) -> tuple[gtsam.Values, SolveReport]:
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
    ordering = None
    converged = error <= params.error_tolerance
    iterations = 0
    eps = np.finfo(float).eps
    while not converged and iterations < params.max_iterations:
        linear = lin.linearize(values)
        old_linear_error = linear.error(values.zeroVectors())
        accepted = stop = False
        while not accepted and not stop:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            damped.push_back(_damping(keys_dims, lam))
            if ordering is None:
                ordering = gtsam.Ordering.ColamdGaussianFactorGraph(damped)
            delta = damped.optimize(ordering)
            linear_change = old_linear_error - linear.error(delta)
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
        converged = bool(gtsam.checkConvergence(params.relative_tolerance, params.absolute_tolerance,
                                                params.error_tolerance, error, new_error))
        error = new_error
        history.append(error)
        if progress is not None:
            progress(iterations, error, lam)
    report = SolveReport(method="lm", iterations=iterations, initial_error=initial_error, final_error=error,
                         seconds=time.perf_counter() - t0, converged=converged, terms=lin.term_errors(values),
                         history=history, details={"lambda": lam})
    return values, report
