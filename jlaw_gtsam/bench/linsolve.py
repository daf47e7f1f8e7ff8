"""Why dense latent blocks are slow in GTSAM, and what helps: one damped linear solve, several ways.

The system is the first LM step (lambda = 1e-3) of a latent chain: the batched
linearization of its MLP transitions and robust observation priors, plus
``sqrt(lambda) I`` damping on every latent. Every way of solving it is checked
against GTSAM's default (multifrontal, COLAMD, EliminatePreferCholesky).
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass

import gtsam
import numpy as np

from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.bench.timing import interleaved
from jlaw_gtsam.core.keys import Z
from jlaw_gtsam.linear.chain import ChainSystem
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.solvers.lm import damping_graph

LAMBDA = 1e-3


@dataclass
class SolveWay:
    case: str
    way: str
    seconds: float
    n: int
    max_rel_diff: float | None  # against GTSAM's default solve
    cpu_per_wall: float | None = None  # >1 means more than one core was busy
    note: str = ""


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _stack(vv: gtsam.VectorValues, T: int) -> np.ndarray:
    return np.stack([vv.at(Z(t)) for t in range(T)])


def per_step_hessians(eq, T: int) -> gtsam.GaussianFactorGraph:
    """The same normal equations as one HessianFactor per pair of consecutive steps (damping included)."""
    hg = gtsam.GaussianFactorGraph()
    D = eq.Hd.shape[1]
    Hd = eq.Hd + LAMBDA * np.eye(D)
    zero, zv = np.zeros((D, D)), np.zeros(D)
    for t in range(T - 1):
        last = t == T - 2
        hg.add(
            gtsam.HessianFactor(
                Z(t), Z(t + 1), Hd[t], eq.Ho[t], eq.g[t], Hd[t + 1] if last else zero, eq.g[t + 1] if last else zv, 0.0
            )
        )
    return hg


def study(T: int, D: int, repeats: int = 3, budget_s: float = 30.0) -> list[SolveWay]:
    spec = ChainSpec(T=T, D=D)
    problem = make_problem(spec)
    values = problem.initial
    lin = BatchLinearizer(problem.learned_graph())
    dims = values.dims()
    keys_dims = sorted((k, dims[k]) for k in lin.keys)
    chain, _ = ChainSystem.build(lin, values)
    linear = lin.linearize(values)
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)
    damped.push_back(damping_graph(keys_dims, LAMBDA))
    colamd = gtsam.Ordering.ColamdGaussianFactorGraph(damped)
    natural = gtsam.Ordering.NaturalGaussianFactorGraph(damped)
    eq = chain.assemble(values)
    hessians = per_step_hessians(eq, T)
    h_colamd = gtsam.Ordering.ColamdGaussianFactorGraph(hessians)
    cpu: dict[str, list[float]] = {}

    def with_cpu(name, fn):
        def run():
            c0, w0 = _cpu(), time.perf_counter()
            out = fn()
            cpu.setdefault(name, []).append((_cpu() - c0) / max(time.perf_counter() - w0, 1e-9))
            return out

        return run

    ways = {
        "GTSAM multifrontal, COLAMD, Cholesky (default)": lambda: _stack(damped.optimize(colamd), T),
        "GTSAM multifrontal, natural ordering": lambda: _stack(damped.optimize(natural), T),
        "GTSAM multifrontal, COLAMD, QR": lambda: _stack(damped.optimize(colamd, gtsam.EliminateQR), T),
        "GTSAM over per-step HessianFactors (COLAMD)": lambda: _stack(hessians.optimize(h_colamd), T),
        "block-tridiagonal Cholesky (torch, this package)": lambda: chain.solve(eq, LAMBDA)[0][:, :D],
    }
    timings = interleaved({k: with_cpu(k, f) for k, f in ways.items()}, repeats, budget_s=budget_s)

    def to_hessians():  # what EliminatePreferCholesky does to every factor first (here one call per factor)
        return [gtsam.HessianFactor(damped.at(i)) for i in range(damped.size())]

    extra = interleaved(
        {
            "GTSAM default, elimination only (no back-substitution)": lambda: damped.eliminateMultifrontal(colamd),
            "GTSAM: each JacobianFactor to a HessianFactor (A^T A in Eigen)": to_hessians,
            "batched linearization to GTSAM JacobianFactors": lambda: lin.linearize(values),
            "batched linearization to block normal equations": lambda: chain.assemble(values),
            "building per-step HessianFactors from them": lambda: per_step_hessians(eq, T),
        },
        repeats,
        budget_s=budget_s,
    )
    case = f"latent T={T} D={D}"
    ref = timings["GTSAM multifrontal, COLAMD, Cholesky (default)"].result
    scale = float(np.abs(ref).max())
    out = []
    flops = T * D**3 * (1 / 3 + 1 + 2)  # potrf + trsm + gemm per step
    for name, t in timings.items():
        diff = float(np.abs(t.result - ref).max() / scale)
        note = ""
        if name.startswith("block-tridiagonal"):
            note = f"{flops / 1e9:.2f} GFLOP, {flops / t.median / 1e9:.1f} GFLOP/s"
        out.append(SolveWay(case, name, t.median, t.n, diff, float(np.median(cpu[name])), note))
    for name, t in extra.items():
        out.append(
            SolveWay(
                case,
                name,
                t.median,
                t.n,
                None,
                note="part of a solve" if name.startswith("GTSAM") else "setup, not a solve",
            )
        )
    return out
