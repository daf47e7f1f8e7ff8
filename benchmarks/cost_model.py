"""Fit the cost model behind ``linear_solver="auto"`` (jlaw_gtsam/linear/cost.py) on this machine.

For a grid of chains (latent chains of block size 2..192, pose+latent chains,
and chains with landmarks and loop closures that need a border) it measures,
in CPU seconds, what one LM iteration costs on each path *beyond* the batched
Jacobians both share:

- GTSAM: building the linear graph (``BatchLinearizer.linearize`` minus the
  Jacobians) and one damped multifrontal solve;
- chain: assembling the normal equations (minus the Jacobians) and one solve.

It then fits each path's costs per unit (non-negative least squares on
relative errors) to the terms `jlaw_gtsam.linear.cost.terms` counts, prints
them as the dictionaries to paste into cost.py, and reports how often the
fitted model picks the path that was measured faster.

    python benchmarks/cost_model.py [--quick] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time

import gtsam
import numpy as np
import torch

from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.core.keys import M, Z
from jlaw_gtsam.factors.latent import landmark_factor, latent_loop_factor
from jlaw_gtsam.linear import cost
from jlaw_gtsam.linear.chain import ChainSystem
from jlaw_gtsam.linear.linearizer import BatchLinearizer, jacobian_chunks
from jlaw_gtsam.solvers.lm import damping_graph


def problems(quick: bool):
    grid = [(T, D) for D in (2, 4, 8, 16, 32, 64, 128, 192) for T in (64, 256, 1024) if T * D * D <= 256 * 192 * 192]
    if quick:
        grid = [(64, 4), (256, 16), (256, 64), (64, 192)]
    for T, D in grid:
        yield f"latent T={T} D={D}", ChainSpec(T=T, D=D, hidden=max(16, min(128, 2 * D))), None
    for T, D in ((128, 4), (256, 16), (256, 64)) if not quick else ((128, 16),):
        yield f"pose+latent T={T} D={D}", ChainSpec(T=T, D=D, poses=True, hidden=max(16, min(128, 2 * D))), None
    for T, D, k in ((256, 4, 8), (256, 16, 8), (256, 64, 4)) if not quick else ((256, 16, 4),):
        yield f"latent T={T} D={D} + {k} landmarks, loops", ChainSpec(T=T, D=D, hidden=max(16, min(128, 2 * D))), k


def with_landmarks(problem, k: int):
    g = problem.learned_graph()
    v = gtsam.Values(problem.initial)
    T, D = problem.spec.T, problem.spec.D
    rng = np.random.default_rng(0)
    for j in range(k):
        v.insert(M(j), rng.normal(size=D))
        for t in range(j, T, max(T // 6, 1)):
            g.add(landmark_factor(Z(t), M(j), D, sigma=1.0))
    for i in range(k):
        g.add(latent_loop_factor(Z(i), Z(T - 1 - i), D, sigma=1.0))
    return g, v


def cpu(fn, repeats):
    out = []
    for _ in range(repeats):
        c = time.process_time()
        fn()
        out.append(time.process_time() - c)
    return float(np.median(out))


def measure(graph, values, repeats):
    lin = BatchLinearizer(graph)
    layouts, _ = ChainSystem.candidates(lin, values)
    dims = values.dims()
    keys_dims = sorted((k, dims[k]) for k in lin.keys)
    damp = damping_graph(keys_dims, 1e-3)

    def jac():
        for grp in lin.groups:
            for _ in jacobian_chunks(grp, values):
                pass

    linear = lin.linearize(values)

    def gsolve():
        d = gtsam.GaussianFactorGraph()
        d.push_back(linear)
        d.push_back(damp)
        return d.optimize()

    jac()
    t_jac = cpu(jac, repeats)
    t_glin = cpu(lambda: lin.linearize(values), repeats)
    t_gsol = cpu(gsolve, repeats)
    rows = []
    g_terms, _ = cost.terms(lin, layouts[0] if layouts else None, {int(k): int(dims[k]) for k in lin.keys})
    t_g = max(t_glin - t_jac, 0.0) + t_gsol
    for lay in layouts:
        cs = ChainSystem(lin, lay)
        eq = cs.assemble(values)
        cs.solve(eq, 1e-3)
        t_asm = cpu(lambda: cs.assemble(values), repeats)
        t_sol = cpu(lambda: cs.solve(eq, 1e-3), repeats)
        _, c_terms = cost.terms(lin, lay, {int(k): int(dims[k]) for k in lin.keys})
        rows.append((lay, max(t_asm - t_jac, 0.0) + t_sol, c_terms))
    return t_jac, t_g, g_terms, rows


def nnls_fit(features: list[dict], times: list[float]) -> dict:
    from scipy.optimize import nnls

    names = list(features[0])
    A = np.array([[f[n] for n in names] for f in features], dtype=float)
    y = np.array(times)
    w = 1.0 / y  # relative errors
    scale = A.max(axis=0)
    scale[scale == 0] = 1.0
    coef, _ = nnls((A / scale) * w[:, None], y * w)
    return {n: float(c / s) for n, c, s in zip(names, coef, scale)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    g_feats, g_times, c_feats, c_times, cases = [], [], [], [], []
    for name, spec, k in problems(args.quick):
        problem = make_problem(spec)
        graph, values = with_landmarks(problem, k) if k else (problem.learned_graph(), problem.initial)
        t_jac, t_g, g_terms, rows = measure(graph, values, args.repeats)
        g_feats.append(g_terms)
        g_times.append(t_g)
        for lay, t_c, c_terms in rows:
            c_feats.append(c_terms)
            c_times.append(t_c)
        cases.append((name, t_jac, t_g, rows, graph, values))
        detail = ", ".join(f"chain[{lay.how} n={lay.n} m={lay.m}] {t * 1e3:.1f} ms" for lay, t, _ in rows)
        print(f"{name}: jacobians {t_jac * 1e3:.1f} ms; beyond them gtsam {t_g * 1e3:.1f} ms, {detail}", flush=True)
    gc, cc = nnls_fit(g_feats, g_times), nnls_fit(c_feats, c_times)
    print("\nGTSAM_COST =", {k: float(f"{v:.3g}") for k, v in gc.items()})
    print("CHAIN_COST =", {k: float(f"{v:.3g}") for k, v in cc.items()})
    right = 0
    for (name, _, t_g, rows, _, _), gf in zip(cases, g_feats):
        if not rows:
            continue
        t_c = min(t for _, t, _ in rows)
        pred_c = min(sum(cc[n] * v for n, v in f.items()) for _, _, f in rows)
        pred_g = sum(gc[n] * v for n, v in gf.items())
        ok = (pred_c < pred_g) == (t_c < t_g)
        right += ok
        print(
            f"  {name}: measured chain {t_c * 1e3:.1f} / gtsam {t_g * 1e3:.1f} ms, "
            f"modelled {pred_c * 1e3:.1f} / {pred_g * 1e3:.1f} ms {'ok' if ok else 'WRONG CHOICE'}"
        )
    print(f"choice right in {right} of {sum(1 for c in cases if c[3])} cases; load {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
