"""Alternating block coordinate descent over the pose block X and the latent block {Z, M}.

With both blocks free, the coupling term ``z_t - h(x_t)`` lets z_t and h(x_t)
meet half way without improving either (the paper's argument). Fixing one
block turns coupling into a one-directional regulariser: in the pose block
it is a learned unary factor ``target_t - h(x_t)`` with the current z_t as
target; in the latent block a prior ``z_t - h(x_t)`` with the current pose.
Every other factor lives in exactly one block. With ``irls=True`` each
coupling factor is reweighted each round by ``c_t = 1 / (1 + (r_t/delta)^2)``,
``r_t = ||h(x_t) - z_t||`` and delta the round's median residual.
"""

from __future__ import annotations

import time
from typing import Callable

import gtsam
import numpy as np

from jlaw_gtsam.errors import JlawError
from jlaw_gtsam.factors.learned import (CouplingFactor, CouplingRecord, ProprioCouplingFactor, decode_poses,
                                        record_of)
from jlaw_gtsam.factors.noise import scaled
from jlaw_gtsam.keys import POSE_CHAR, key_char
from jlaw_gtsam.linearize import BatchLinearizer
from jlaw_gtsam.solvers.lm import LMParams, optimize
from jlaw_gtsam.solvers.report import SolveReport
from jlaw_gtsam.values import subset

BLOCK_SOLVERS = ("lm", "isam2")


class BlockSplit:
    """The factors of a coupled graph sorted into pose-only, latent-only and coupling."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph):
        self.pose = gtsam.NonlinearFactorGraph()
        self.latent = gtsam.NonlinearFactorGraph()
        self.couplings: list[CouplingRecord] = []
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None:
                continue
            chars = {key_char(k) for k in f.keys()}
            if chars == {POSE_CHAR}:
                self.pose.add(f)
            elif POSE_CHAR not in chars:
                self.latent.add(f)
            else:
                rec = record_of(f)
                if not isinstance(rec, CouplingRecord) or rec.key_z is None:
                    raise JlawError(f"factor {i} ({type(f).__name__}) joins poses and latents but is not a "
                                    "CouplingFactor; alternating cannot split it into blocks")
                self.couplings.append(rec)
        if not self.couplings:
            raise JlawError("the graph has no CouplingFactor: there is nothing to alternate over")

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """||h(x_t) - z_t|| per coupling factor (unwhitened, as the paper's IRLS uses)."""
        out = np.empty(len(self.couplings))
        for idx, (dec, recs) in self._by_decoder():
            T = np.stack([values.atPose3(r.key_pose).matrix() for r in recs])
            h, _ = decode_poses(dec, T, recs[0].dim, False)
            z = np.stack([values.atVector(r.key_z) for r in recs])
            out[idx] = np.linalg.norm(h - z, axis=1)
        return out

    def decoded(self, values: gtsam.Values) -> list[np.ndarray]:
        out: list = [None] * len(self.couplings)
        for idx, (dec, recs) in self._by_decoder():
            T = np.stack([values.atPose3(r.key_pose).matrix() for r in recs])
            h, _ = decode_poses(dec, T, recs[0].dim, False)
            for i, row in zip(idx, h):
                out[i] = row
        return out

    def _by_decoder(self):
        groups: dict[int, list[int]] = {}
        for i, r in enumerate(self.couplings):
            groups.setdefault(id(r.network), []).append(i)
        for idx in groups.values():
            yield np.array(idx), (self.couplings[idx[0]].network, [self.couplings[i] for i in idx])

    def pose_block(self, values: gtsam.Values, weights: np.ndarray) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.push_back(self.pose)
        for r, c in zip(self.couplings, weights):
            g.add(CouplingFactor(r.network, r.key_pose, None, _weighted(r.noise_model, c),
                                 target=values.atVector(r.key_z)))
        return g

    def latent_block(self, values: gtsam.Values, weights: np.ndarray) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        g.push_back(self.latent)
        for r, c, h in zip(self.couplings, weights, self.decoded(values)):
            g.add(ProprioCouplingFactor(None, r.key_z, None, _weighted(r.noise_model, c), target=h))
        return g


def _weighted(model, c):
    return model if c == 1.0 else scaled(model, 1.0 / np.sqrt(max(c, 1e-12)))


def irls_weights(residuals: np.ndarray) -> np.ndarray:
    """c_t = 1 / (1 + (r_t / delta)^2), delta the median residual (all ones if delta is 0)."""
    delta = float(np.median(residuals)) if len(residuals) else 0.0
    if delta <= 0 or not np.isfinite(delta):
        return np.ones_like(residuals)
    return 1.0 / (1.0 + (residuals / delta) ** 2)


def solve_block(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, block_solver: str,
                lm_params: LMParams | None, isam2_updates: int = 10) -> tuple[gtsam.Values, int]:
    """Solve one block; return the full Values with the block's variables updated, and iterations."""
    if block_solver == "lm":
        est, rep = optimize(graph, values, lm_params, allow_unused=True)
        return est, rep.iterations
    keys = sorted({k for i in range(graph.size()) for k in graph.at(i).keys()})
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.0)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    isam.update(graph, subset(values, keys))
    last = graph.error(isam.calculateEstimate())
    n = 1
    for n in range(2, isam2_updates + 1):
        isam.update()
        err = graph.error(isam.calculateEstimate())
        if abs(last - err) <= 1e-9 * max(1.0, last):
            break
        last = err
    est = gtsam.Values(values)
    est.update(isam.calculateEstimate())
    return est, n


def alternating(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, rounds: int = 6, irls: bool = False,
                block_solver: str = "lm", lm_params: LMParams | None = None,
                progress: Callable[[int, float], None] | None = None) -> tuple[gtsam.Values, SolveReport]:
    """Pose block then latent block, ``rounds`` times; returns (estimate, report).

    ``report.history`` holds the full objective (unit coupling weights) after
    each round; ``report.details['weights']`` the last IRLS weights.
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
    block_iterations = []
    for k in range(int(rounds)):
        if irls:
            weights = irls_weights(split.residuals(values))
        values, n_pose = solve_block(split.pose_block(values, weights), values, block_solver, lm_params)
        values, n_lat = solve_block(split.latent_block(values, weights), values, block_solver, lm_params)
        block_iterations.append((n_pose, n_lat))
        history.append(full.error(values))
        if progress is not None:
            progress(k + 1, history[-1])
    report = SolveReport(method="alternating" + ("+irls" if irls else ""), iterations=int(rounds),
                         initial_error=initial_error, final_error=history[-1],
                         seconds=time.perf_counter() - t0, converged=True, terms=full.term_errors(values),
                         history=history, details={"weights": weights, "block_iterations": block_iterations,
                                                   "block_solver": block_solver})
    return values, report
