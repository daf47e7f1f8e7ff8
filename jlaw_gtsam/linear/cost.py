"""A measured cost model for choosing the linear solver of one LM iteration (``linear_solver="auto"``).

Both solvers share the batched Jacobians of the learned factors, so only what
differs is modelled, as a sum of a few counted terms times a cost per unit:

- GTSAM's path builds one ``JacobianFactor`` per factor (learned factors from
  numpy; natives linearized by GTSAM), converts each to a Hessian (``A^T A``,
  dense, identity blocks included) and eliminates variable by variable;
- the chain path sums the normal equations with batched products per group of
  rows (scaled identities stay diagonal), then runs the block recursion: a
  few torch calls per stage, ``n^2 (n + r)`` flops per stage for ``r``
  right-hand sides, plus the border's dense Schur complement.

The costs per unit (`GTSAM_COST`, `CHAIN_COST`) are least-squares fits to
per-iteration times measured on the benchmark machine by
``benchmarks/cost_model.py`` (which prints them; docs/benchmarks.md lists the
fit). What matters for the choice is their ratio, which moves much less
between machines than the times themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam

from jlaw_gtsam.linear.chain import ChainLayout
from jlaw_gtsam.linear.linearizer import BatchLinearizer, chunk_count

#: seconds per unit of each term: the non-negative least-squares fit of benchmarks/cost_model.py on the benchmark
#: machine (2-core shared Xeon, torch 2.13 CPU with 1 thread, gtsam 4.3.0; 28 chains of block size 2..192, with
#: poses, with landmarks and loops; the fitted model picked the measured-faster path in 28 of 28)
GTSAM_COST = {
    "factors": 3.23e-06,  # per factor: JacobianFactor construction / linearization, conversion, bookkeeping
    "hessian_flops": 1.92e-10,  # per multiply-add of A^T A over each factor's dense [A | b]
    "variables": 3.52e-06,  # per variable eliminated
    "elimination_flops": 9.7e-11,  # per multiply-add of the elimination (chain order)
}
CHAIN_COST = {
    "groups": 6.25e-04,  # per group of rows summed in batch (learned chunks, vector factor groups, sparse natives)
    "gram_flops": 1.37e-10,  # per multiply-add of the dense products A_i^T A_j
    "sparse_natives": 1.11e-05,  # per native factor linearized by GTSAM and read back as nonzeros
    "stages": 2.7e-05,  # per stage of the recursion (torch call overhead)
    "recursion_flops": 8.7e-11,  # per multiply-add of the recursion
    "border_flops": 9.89e-11,  # per multiply-add of the border's Schur complement
}


def _learned_terms(lin: BatchLinearizer) -> tuple[int, float, float, int]:
    """(factors, GTSAM Hessian flops, chain Gram flops, chunks) of the learned factors."""
    factors, hess, gram, chunks = 0, 0.0, 0.0, 0
    for g in lin.groups:
        rec = g.records[0]
        B, rows = len(g.records), rec.dim
        cols = rec.slot_dims()
        ident = set(getattr(rec, "identity_slots", ()))
        factors += B
        hess += B * rows * (sum(cols) + 1) ** 2
        dense = [c for i, c in enumerate(cols) if i not in ident]
        gram += B * rows * (sum(dense) ** 2 + sum(cols))
        chunks += chunk_count(g)
    return factors, hess, gram, chunks


def _native_terms(lin: BatchLinearizer, dims: dict[int, int]) -> tuple[int, float, int, int]:
    """(factors, Hessian flops, batched vector groups, natives left to GTSAM's linearization) of the natives."""
    hess = 0.0
    groups: set[tuple] = set()
    rest = 0
    for i in range(lin.native.size()):
        f = lin.native.at(i)
        if f is None:
            continue
        keys = list(f.keys())
        rows = int(f.dim())
        cols = sum(dims.get(k, 0) for k in keys)
        hess += rows * (cols + 1) ** 2
        if isinstance(f, gtsam.PriorFactorVector | gtsam.BetweenFactorVector):
            groups.add((type(f), rows))
        else:
            rest += 1
    return lin.native.size(), hess, len(groups), rest


@dataclass
class SolverChoice:
    """What the model predicted per LM iteration, and the layout chosen (None: GTSAM's solver)."""

    layout: ChainLayout | None
    gtsam_s: float
    chain_s: float | None
    #: the solver measured faster on an earlier solve of the same structure (`jlaw_gtsam.solvers.lm`), if any
    measured: str | None = None

    def describe(self) -> str:
        if self.chain_s is None:
            return f"gtsam (no chain layout; modelled {self.gtsam_s * 1e3:.1f} ms/iteration)"
        pick = "chain" if self.layout is not None else "gtsam"
        return f"{pick} (modelled ms/iteration: chain {self.chain_s * 1e3:.1f}, gtsam {self.gtsam_s * 1e3:.1f})"


def terms(lin: BatchLinearizer, layout: ChainLayout | None, dims: dict[int, int]) -> tuple[dict, dict]:
    """The counted terms of both models (for the fit in benchmarks/cost_model.py and for the choice)."""
    lf, lhess, lgram, chunks = _learned_terms(lin)
    nf, nhess, vgroups, rest = _native_terms(lin, dims)
    nvars = len(lin.keys)
    if layout is not None:
        S, n, m = layout.num_stages, layout.n, layout.m
        elim = S * n**3 + S * n * n * m + m**3
        rec = S * n * n * (n + 1 + m)
        border = m**3 + S * n * m * m
    else:  # no chain structure: a rough elimination estimate (dense per variable)
        S = 0
        elim = sum(d**3 for d in dims.values()) * 4.0
        rec = border = 0.0
    g = {"factors": lf + nf, "hessian_flops": lhess + nhess, "variables": nvars, "elimination_flops": elim}
    c = {
        "groups": chunks + vgroups + (1 if rest else 0),
        "gram_flops": lgram,
        "sparse_natives": rest,
        "stages": S,
        "recursion_flops": rec,
        "border_flops": border,
    }
    return g, c


def _dims(lin: BatchLinearizer, layout: ChainLayout | None) -> dict[int, int]:
    if layout is not None:
        return {int(k): int(d) for k, d in zip(layout.keys, layout.dims)}
    out: dict[int, int] = {}
    for g in lin.groups:
        for rec in g.records:
            out.update(zip(rec.keys, rec.slot_dims()))
    for i in range(lin.native.size()):
        f = lin.native.at(i)
        if f is not None and len(f.keys()) == 1:
            out.setdefault(f.keys()[0], int(f.dim()))
    return out


def gtsam_seconds(lin: BatchLinearizer, layout: ChainLayout | None = None) -> float:
    g, _ = terms(lin, layout, _dims(lin, layout))
    return sum(GTSAM_COST[k] * v for k, v in g.items())


def chain_seconds(lin: BatchLinearizer, layout: ChainLayout) -> float:
    _, c = terms(lin, layout, _dims(lin, layout))
    return sum(CHAIN_COST[k] * v for k, v in c.items())


def choose_solver(lin: BatchLinearizer, layouts: list[ChainLayout]) -> SolverChoice:
    """The cheaper of GTSAM's solver and the chain solve in its cheapest layout, by the model."""
    if not layouts:
        return SolverChoice(None, gtsam_seconds(lin), None)
    priced = []
    for lay in layouts:
        g_terms, c_terms = terms(lin, lay, _dims(lin, lay))
        priced.append(
            (
                sum(CHAIN_COST[k] * v for k, v in c_terms.items()),
                sum(GTSAM_COST[k] * v for k, v in g_terms.items()),
                lay,
            )
        )
    c, g, best = min(priced, key=lambda x: x[0])
    return SolverChoice(best if c < g else None, g, c)


__all__ = ["GTSAM_COST", "CHAIN_COST", "SolverChoice", "terms", "gtsam_seconds", "chain_seconds", "choose_solver"]
