"""Where one warm `jlaw_gtsam.optimize` spends its CPU time, by part (the profile table of docs/benchmarks.md).

A few coarse functions are wrapped with CPU-time counters for the duration of
the measurement (and restored after), so the profile adds almost nothing to
what it measures, unlike a per-call profiler on a loop of small BLAS calls.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.linear import chain as chain_mod
from jlaw_gtsam.linear import linearizer as lin_mod
from jlaw_gtsam.solvers import lm as lm_mod


@dataclass
class Part:
    name: str
    seconds: float  # CPU seconds per solve
    share: float


@contextmanager
def _counters(acc: dict[str, float]) -> Iterator[None]:
    patched = []

    def wrap(obj, attr, label, split=None):
        orig = getattr(obj, attr)

        def timed(*a, **k):
            name = label if split is None else split(a, k)
            c = time.process_time()
            try:
                return orig(*a, **k)
            finally:
                acc[name] = acc.get(name, 0.0) + time.process_time() - c

        setattr(obj, attr, timed)
        patched.append((obj, attr, orig))

    def jac_or_forward(a, k):
        jac = k.get("jacobians", a[2] if len(a) > 2 else False)
        return "jacobians" if jac else "forward"

    wrap(lin_mod, "evaluate_records", None, jac_or_forward)
    wrap(chain_mod.ChainSystem, "assemble", "assemble")
    wrap(chain_mod.ChainSystem, "solve", "chain_solve")
    wrap(lm_mod._GtsamSteps, "step", "gtsam_solve")
    wrap(lin_mod.BatchLinearizer, "linearize", "gtsam_linearize")
    wrap(lin_mod.BatchLinearizer, "error", "error")
    wrap(lin_mod.BatchLinearizer, "term_errors", "error")
    wrap(lm_mod, "_stepper", "stepper")
    wrap(lin_mod.BatchLinearizer, "__init__", "grouping")
    try:
        yield
    finally:
        for obj, attr, orig in reversed(patched):
            setattr(obj, attr, orig)


def lm_profile(spec: ChainSpec, repeats: int = 3, linear_solver: str = "auto") -> tuple[list[Part], float, str]:
    """(parts, CPU seconds per solve, solver used) of warm ``optimize`` on the benchmark problem ``spec``."""
    problem = make_problem(spec)
    graph, initial = problem.learned_graph(), problem.initial
    params = lm_mod.LMParams(linear_solver=linear_solver)
    _, rep = lm_mod.optimize(graph, initial, params)  # warm
    acc: dict[str, float] = {}
    totals = []
    with _counters(acc):
        for _ in range(repeats):
            c = time.process_time()
            lm_mod.optimize(graph, initial, params)
            totals.append(time.process_time() - c)
    total = float(np.sum(totals))
    per = {k: v / repeats for k, v in acc.items()}
    jac, fwd = per.get("jacobians", 0.0), per.get("forward", 0.0)
    names = {
        "jacobians": "learned factors: batched Jacobians (traced tangent pass) and residuals",
        "assemble": "chain: normal equations (batched A^T A, A^T b; native vector factors from arrays)",
        "chain_solve": "chain: block-tridiagonal Cholesky + back-substitution (torch)",
        "gtsam_linearize": "GTSAM path: JacobianFactors from numpy, natives linearized by GTSAM",
        "gtsam_solve": "GTSAM path: damped multifrontal solve",
        "error": "objective at trial points: natives (GTSAM) + robust losses",
        "forward": "learned factors: forward passes for the objective",
        "stepper": "layout search + cost model (once per solve)",
        "grouping": "grouping factors by network (once per solve)",
    }
    parts = {
        "jacobians": jac,
        "assemble": per.get("assemble", 0.0) - (jac if "assemble" in per else 0.0),
        "chain_solve": per.get("chain_solve", 0.0),
        "gtsam_linearize": per.get("gtsam_linearize", 0.0) - (jac if "gtsam_linearize" in per else 0.0),
        "gtsam_solve": per.get("gtsam_solve", 0.0),
        "error": per.get("error", 0.0) - fwd,
        "forward": fwd,
        "stepper": per.get("stepper", 0.0),
        "grouping": per.get("grouping", 0.0),
    }
    mean = total / repeats
    out = [Part(names[k], v, v / mean) for k, v in parts.items() if v > 0]
    rest = mean - sum(p.seconds for p in out)
    out.append(Part("other: LM loop, retract, checks, report", max(rest, 0.0), max(rest, 0.0) / mean))
    return out, mean, str(rep.details.get("linear_solver"))


__all__ = ["Part", "lm_profile"]
