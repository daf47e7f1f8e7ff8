"""Windows of a long recording, solved independently: the workload for `jlaw_gtsam.core.parallel`.

A window is plain data (a `ChainSpec`, a dict of numbers) so it can travel to
a worker process or a Ray task; `solve_window` rebuilds the graph there.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict

import numpy as np

from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.core.keys import Z
from jlaw_gtsam.solvers.lm import LMParams, optimize


def window_specs(n: int, T: int, D: int, seed: int = 0) -> list[dict]:
    """n windows (dicts, picklable) of a latent chain, each with its own seed."""
    return [asdict(ChainSpec(T=T, D=D, seed=seed + i)) for i in range(n)]


def solve_window(spec: dict) -> dict:
    """Build the window's graph from its spec and solve it (top-level, so it pickles)."""
    s = ChainSpec(**spec)
    problem = make_problem(s)
    t0 = time.perf_counter()
    est, rep = optimize(problem.learned_graph(), problem.initial, LMParams(linear_solver="auto"))
    return {
        "seed": s.seed,
        "final_error": rep.final_error,
        "iterations": rep.iterations,
        "seconds": time.perf_counter() - t0,
        "z": np.stack([est.atVector(Z(t)) for t in range(s.T)]),
    }


def worker_pid(_item) -> int:
    """A no-op that needs this module (so torch and GTSAM) imported: times a worker's start-up."""
    return os.getpid()
