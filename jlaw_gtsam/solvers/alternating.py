"""Alternating block coordinate descent over the pose block X and the latent block {Z, M}.

With both blocks free, the coupling term ``z_t - h(x_t)`` lets z_t and h(x_t)
meet half way without improving either (the paper's argument). Fixing one
block turns coupling into a one-directional regulariser: in the pose block
it is a learned unary factor ``target_t - h(x_t)`` with the current z_t as
target; in the latent block a prior ``z_t - h(x_t)`` with the current pose.
Every other factor lives in exactly one block. With ``irls=True`` each
coupling factor is reweighted by ``c_t = 1 / (1 + (r_t/delta)^2)``,
``r_t = ||h(x_t) - z_t||`` and delta the median residual, computed *after*
each outer iteration (the paper's schedule): round 1 runs with unit weights,
round k + 1 with the weights of the estimate after round k.

Each block is solved by LM (``block_solver="lm"``, this package's batch LM),
iSAM2, or the paper's L-BFGS with strong Wolfe line search (``"lbfgs"``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import POSE_CHAR, key_char
from jlaw_gtsam.core.values import subset
from jlaw_gtsam.factors.coupling import CouplingRecord
from jlaw_gtsam.factors.graph import Graph, records_and_terms
from jlaw_gtsam.factors.noise import scaled
from jlaw_gtsam.factors.proprio import latent_target_factor
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.solvers.incremental import IncrementalSmoother
from jlaw_gtsam.solvers.lbfgs import lbfgs
from jlaw_gtsam.solvers.lm import LMParams, optimize
from jlaw_gtsam.solvers.report import SolveReport

BLOCK_SOLVERS = ("lm", "isam2", "lbfgs")
#: L-BFGS settings of a block solve (``alternating(..., lbfgs_params=...)`` overrides them)
LBFGS_BLOCK = {"max_iterations": 200, "relative_tolerance": 1e-9}


class BlockSplit:
    """The factors of a coupled graph sorted into pose-only, latent-only and coupling (with their terms)."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph):
        self.pose = Graph()
        self.latent = Graph()
        self.couplings: list[CouplingRecord] = []
        for i, f, rec, term in records_and_terms(graph):
            chars = {key_char(k) for k in f.keys()}
            if chars == {POSE_CHAR}:
                self.pose.add(f, term)
            elif POSE_CHAR not in chars:
                self.latent.add(f, term)
            elif getattr(rec, "joins_blocks", False):
                self.couplings.append(rec)
            else:
                raise JlawError(
                    f"factor {i} ({type(f).__name__}) joins poses and latents but is not a "
                    "CouplingFactor; alternating cannot split it into blocks"
                )
        if not self.couplings:
            raise JlawError("the graph has no CouplingFactor: there is nothing to alternate over")

    def decoded(self, values: gtsam.Values) -> np.ndarray:
        """h(x_t) (C, D) of every coupling factor."""
        return CouplingRecord.decode(self.couplings, values)

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """||h(x_t) - z_t|| per coupling factor (unwhitened, as the paper's IRLS uses)."""
        z = np.stack([values.atVector(r.key_z) for r in self.couplings])
        return np.linalg.norm(self.decoded(values) - z, axis=1)

    def pose_block(self, values: gtsam.Values, weights: np.ndarray) -> Graph:
        g = Graph(self.pose)
        for r, c in zip(self.couplings, weights):
            g.add(r.pose_block_factor(values, _weighted(r.noise_model, c)), "couple")
        return g

    def latent_block(self, values: gtsam.Values, weights: np.ndarray) -> Graph:
        g = Graph(self.latent)
        for r, c, h in zip(self.couplings, weights, self.decoded(values)):
            g.add(latent_target_factor(r.key_z, h, _weighted(r.noise_model, c)), "couple")
        return g


def _weighted(model, c):
    return model if c == 1.0 else scaled(model, 1.0 / np.sqrt(max(c, 1e-12)))


def irls_weights(residuals: np.ndarray) -> np.ndarray:
    """c_t = 1 / (1 + (r_t / delta)^2), delta the median residual (all ones if delta is 0)."""
    delta = float(np.median(residuals)) if len(residuals) else 0.0
    if delta <= 0 or not np.isfinite(delta):
        return np.ones_like(residuals)
    return 1.0 / (1.0 + (residuals / delta) ** 2)


def solve_block(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    block_solver: str,
    lm_params: LMParams | None,
    isam2_updates: int = 10,
    lbfgs_params: dict | None = None,
) -> tuple[gtsam.Values, int, bool]:
    """Solve one block; return the full Values with the block's variables updated, iterations, and whether
    the block solver converged (LM / L-BFGS: their own tests; iSAM2: the error stopped changing)."""
    if block_solver == "lm":
        est, rep = optimize(graph, values, lm_params, allow_unused=True)
        return est, rep.iterations, bool(rep.converged)
    if block_solver == "lbfgs":
        est, rep = lbfgs(graph, values, **{**LBFGS_BLOCK, **(lbfgs_params or {})})
        return est, rep.iterations, bool(rep.converged)
    keys = sorted({k for i in range(graph.size()) for k in graph.at(i).keys()})
    smoother = IncrementalSmoother(relinearize_threshold=0.0)
    smoother.step(graph, subset(values, keys), estimate="none")
    last = graph.error(smoother.estimate())
    n = 1
    converged = False
    for n in range(2, isam2_updates + 1):
        smoother.update()
        err = graph.error(smoother.estimate())
        if abs(last - err) <= 1e-9 * max(1.0, last):
            converged = True
            break
        last = err
    est = gtsam.Values(values)
    est.update(smoother.estimate())
    return est, n, converged


def alternating(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    rounds: int = 6,
    irls: bool = False,
    block_solver: str = "lm",
    lm_params: LMParams | None = None,
    progress: Callable[[int, float], None] | None = None,
    tolerance: float = 1e-5,
    lbfgs_params: dict | None = None,
) -> tuple[gtsam.Values, SolveReport]:
    """Pose block then latent block, ``rounds`` times (the paper's K); returns (estimate, report).

    ``report.history`` holds the full objective (unit coupling weights) after
    each round; ``report.details['weights']`` the IRLS weights the last round
    used and ``details['next_weights']`` those computed after it.
    ``report.converged``: the last round changed the full objective by at most
    ``tolerance`` (relative), both of its block solves converged, and (IRLS) the
    weights moved by at most ``tolerance`` (max-abs) from the ones it used.
    """
    if block_solver not in BLOCK_SOLVERS:
        raise JlawError(f"block_solver must be one of {BLOCK_SOLVERS}, got {block_solver!r}")
    if int(rounds) < 1:
        raise JlawError(f"rounds must be >= 1, got {rounds}")
    t0 = time.perf_counter()
    split = BlockSplit(graph)
    full = BatchLinearizer(graph)
    full.check_values(initial)
    values = gtsam.Values(initial)
    initial_error = full.error(values)
    history = [initial_error]
    weights = np.ones(len(split.couplings))
    used = weights
    block_iterations, block_converged = [], []
    for k in range(int(rounds)):
        used = weights
        values, n_pose, c_pose = solve_block(
            split.pose_block(values, used), values, block_solver, lm_params, lbfgs_params=lbfgs_params
        )
        values, n_lat, c_lat = solve_block(
            split.latent_block(values, used), values, block_solver, lm_params, lbfgs_params=lbfgs_params
        )
        block_iterations.append((n_pose, n_lat))
        block_converged.append((c_pose, c_lat))
        history.append(full.error(values))
        if irls:  # the paper: weights from the residuals after each outer iteration, for the next one
            weights = irls_weights(split.residuals(values))
        if progress is not None:
            progress(k + 1, history[-1])
    change = abs(history[-2] - history[-1]) / max(abs(history[-2]), 1e-300)
    converged = change <= tolerance and all(block_converged[-1])
    if irls:
        converged = converged and float(np.max(np.abs(weights - used), initial=0.0)) <= tolerance
    report = SolveReport(
        method="alternating" + ("+irls" if irls else "") + ("" if block_solver == "lm" else f"-{block_solver}"),
        iterations=int(rounds),
        initial_error=initial_error,
        final_error=history[-1],
        seconds=time.perf_counter() - t0,
        converged=bool(converged),
        terms=full.term_errors(values),
        history=history,
        details={
            "weights": used,
            "next_weights": weights,
            "block_iterations": block_iterations,
            "block_converged": block_converged,
            "block_solver": block_solver,
            "last_relative_change": change,
        },
    )
    return values, report
