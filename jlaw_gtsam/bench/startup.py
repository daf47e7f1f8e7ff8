"""Start-up costs, each measured in a fresh interpreter: ``jlaw --help``, and import + the first small solve.

A fresh process is the only honest measurement: torch's and GTSAM's imports
and any lazy initialisation inside them (the first ``torch.func`` call used to
import ``torch._dynamo``: seconds) happen once per process, which is what
every ``jlaw`` command and every worker of ``map_windows`` pays.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

#: the problem of the first-solve measurement (the issue's: a latent chain, T=64, D=16)
FIRST_SOLVE = {"T": 64, "D": 16}

_SCRIPT = r"""
import json, sys, time
t0 = time.perf_counter()
import torch
torch.set_num_threads({threads})
import gtsam
import jlaw_gtsam as jl
from jlaw_gtsam.bench.problems import ChainSpec, make_problem
t1 = time.perf_counter()
p = make_problem(ChainSpec(T={T}, D={D}))
g = p.learned_graph()
t2 = time.perf_counter()
_, rep = jl.optimize(g, p.initial)
t3 = time.perf_counter()
warm = []
for _ in range(5):
    a = time.perf_counter()
    jl.optimize(g, p.initial)
    warm.append(time.perf_counter() - a)
warm.sort()
print(json.dumps({{"import_s": t1 - t0, "build_s": t2 - t1, "first_s": t3 - t2, "warm_s": warm[2],
                  "iterations": rep.iterations, "dynamo": "torch._dynamo" in sys.modules}}))
"""


@dataclass
class FirstSolve:
    import_s: float
    first_s: float
    warm_s: float
    iterations: int
    dynamo_imported: bool
    runs: int

    @property
    def overhead_s(self) -> float:
        """What the first solve costs beyond a warm one."""
        return self.first_s - self.warm_s


def first_solve(repeats: int = 3, threads: int = 1) -> FirstSolve:
    """Import + first ``optimize`` (T=64, D=16) against a warm one, each in a fresh process; medians."""
    runs = []
    for _ in range(repeats):
        code = _SCRIPT.format(threads=threads, **FIRST_SOLVE)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, check=True)
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    med = {k: float(np.median([r[k] for r in runs])) for k in ("import_s", "first_s", "warm_s")}
    return FirstSolve(
        med["import_s"], med["first_s"], med["warm_s"], runs[-1]["iterations"], any(r["dynamo"] for r in runs), repeats
    )


def help_seconds(repeats: int = 3) -> tuple[float, bool]:
    """Median wall time of ``jlaw --help`` in a fresh process, and whether it imported torch or gtsam."""
    code = (
        "import sys\nfrom jlaw_gtsam.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('HEAVY' if ('torch' in sys.modules or 'gtsam' in sys.modules) else 'LIGHT', file=sys.stderr)\n"
    )
    times, heavy = [], False
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
        times.append(time.perf_counter() - t0)
        heavy = heavy or "HEAVY" in out.stderr
    return float(np.median(times)), heavy


__all__ = ["FIRST_SOLVE", "FirstSolve", "first_solve", "help_seconds"]
