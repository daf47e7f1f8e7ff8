"""Classical pose-graph SLAM with GTSAM: batch Levenberg-Marquardt and incremental iSAM2 on a `PoseGraph`.

Both return ``(values, SolveReport)`` like every solver of the package.
Batch is GTSAM's own ``LevenbergMarquardtOptimizer`` (progress through its
``iterationHook``); incremental feeds the graph pose by pose to
`jlaw_gtsam.solvers.incremental.IncrementalSmoother`, the package's iSAM2 driver.
A solve whose error is not finite, that ends above where it started, or in
which LM could not take a single step (GTSAM then reports "converged" on the
unchanged error), is an error, not a result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import gtsam

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.slam.g2o import PoseGraph, gtsam_message, relative_pose, value_at
from jlaw_gtsam.solvers.incremental import IncrementalSmoother
from jlaw_gtsam.solvers.report import SolveReport


def _check_solution(pg: PoseGraph, initial_error: float, final_error: float, method: str) -> None:
    if not (math.isfinite(initial_error) and math.isfinite(final_error)):
        raise JlawError(
            f"{pg.path}: {method} gave a non-finite error ({initial_error} -> {final_error}); "
            "check the file's information matrices"
        )
    if final_error > initial_error * (1 + 1e-9) + 1e-12:
        raise JlawError(
            f"{pg.path}: {method} ended above its initial error ({initial_error:.6g} -> "
            f"{final_error:.6g}); the problem is ill-conditioned"
        )


def solve_batch(
    pg: PoseGraph, max_iterations: int = 100, progress: Callable[[int, float], None] | None = None
) -> tuple[gtsam.Values, SolveReport]:
    """Levenberg-Marquardt with GTSAM's default parameters; ``progress(iteration, error)`` after each
    iteration. Converged means GTSAM stopped on its own test before ``max_iterations``."""
    if max_iterations < 1:
        raise JlawError(f"max_iterations must be >= 1, got {max_iterations}")
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    history: list[float] = []

    def hook(iteration: int, error_before: float, error_after: float) -> None:
        history.append(float(error_after))
        if progress is not None:
            progress(int(iteration), float(error_after))

    params.iterationHook = hook
    t0 = time.perf_counter()
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(pg.graph, pg.initial, params)
        initial_error = float(opt.error())
        values = opt.optimize()
    except RuntimeError as exc:
        raise JlawError(f"{pg.path}: GTSAM LM failed: {gtsam_message(exc)}") from None
    seconds = time.perf_counter() - t0
    final_error = float(pg.graph.error(values))
    _check_solution(pg, initial_error, final_error, "LM")
    if initial_error > 0 and not final_error < initial_error and opt.lambda_() >= params.getlambdaUpperBound():
        # GTSAM's LM swallows an indeterminate or overflowing linear system: it raises lambda to its bound,
        # takes no step and then reports "converged" on the unchanged error
        raise JlawError(
            f"{pg.path}: Levenberg-Marquardt could not take a single step from error {initial_error:.6g} "
            "(the linear system is singular or overflows; are the information matrices too large?)"
        )
    iterations = int(opt.iterations())
    converged = iterations < max_iterations or (
        len(history) >= 2 and gtsam.checkConvergence(params, history[-2], history[-1])
    )
    return values, SolveReport(
        method="lm",
        iterations=iterations,
        initial_error=initial_error,
        final_error=final_error,
        seconds=seconds,
        converged=bool(converged),
        history=[initial_error] + history,
    )


def solve_isam2(
    pg: PoseGraph,
    progress: Callable[[int, int], None] | None = None,
    relinearize_threshold: float = 0.1,
    relinearize_skip: int = 10,
    final_updates: int = 0,
) -> tuple[gtsam.Values, SolveReport]:
    """Incremental smoothing with iSAM2, one pose per step in key order.

    At the step of pose k the solver gets every factor whose keys are all <= k, and pose k's
    initial value is the current *estimate* of its most recent already-added neighbour composed
    with the edge between them (the odometry edge in a sequential file), as GTSAM's iSAM2
    examples do. A pose with no edge yet to the poses already added is carried over to a later
    step. ``progress(poses_done, total)`` is called after each pose.

    ``report.step_seconds`` holds one latency per step: the update plus reading back the
    estimate of the new poses (iSAM2 back-substitutes lazily, so the update alone would hide
    part of the per-step cost). Defaults are GTSAM's own ``ISAM2Params`` (threshold 0.1, skip 10).
    ``final_updates`` extra updates with forced relinearisation of all poses may follow the last
    step (they polish the estimate towards the batch solution; they are counted in ``iterations``
    and ``seconds``, not in ``step_seconds``).
    """
    if relinearize_threshold < 0 or not math.isfinite(relinearize_threshold):
        raise JlawError(f"relinearize_threshold must be a finite number >= 0, got {relinearize_threshold}")
    if relinearize_skip < 1:
        raise JlawError(f"relinearize_skip must be >= 1, got {relinearize_skip}")
    if final_updates < 0:
        raise JlawError(f"final_updates must be >= 0, got {final_updates}")
    factors = [pg.graph.at(i) for i in range(pg.graph.size())]
    keys = sorted(int(k) for k in pg.initial.keys())
    key_set = set(keys)
    buckets: dict[int, list] = {k: [] for k in keys}
    for f in factors:
        fk = [int(k) for k in f.keys()]
        if not fk or any(k not in key_set for k in fk):
            raise JlawError(f"{pg.path}: a factor refers to keys without an initial value")
        buckets[max(fk)].append(f)

    smoother = IncrementalSmoother(relinearize_threshold=relinearize_threshold, relinearize_skip=relinearize_skip)
    added: set[int] = set()
    newest: dict[int, object] = {}  # estimate of the newest poses, read back right after their update
    pending_keys: list[int] = []
    pending_factors: list = []

    def estimate(n: int):
        return newest[n] if n in newest else smoother.estimate_of(n, pg.initial)

    t0 = time.perf_counter()
    try:
        for done, k in enumerate(keys, start=1):
            pending_keys.append(k)
            pending_factors.extend(buckets[k])
            init = place_pending(pending_keys, pending_factors, added, estimate, pg.initial, pg.is3d)
            if init is not None:
                new_factors = gtsam.NonlinearFactorGraph()
                for f in pending_factors:
                    new_factors.add(f)
                new_values = gtsam.Values()
                for pk in pending_keys:
                    new_values.insert(pk, init[pk])
                est = smoother.step(new_factors, new_values, estimate="new")
                newest = {pk: value_at(est, pk, pg.is3d) for pk in pending_keys}
                added.update(pending_keys)
                pending_keys, pending_factors = [], []
            if progress is not None:
                progress(done, len(keys))
        if pending_keys:  # only for a graph not anchored by any unary factor
            raise JlawError(f"{pg.path}: {len(pending_keys)} poses could not be anchored (no prior or edge)")
        smoother.update(int(final_updates), relinearize_all=True)
        values = smoother.estimate()
    except RuntimeError as exc:
        raise JlawError(f"{pg.path}: GTSAM iSAM2 failed: {gtsam_message(exc)}") from None
    seconds = time.perf_counter() - t0
    initial_error, final_error = float(pg.graph.error(pg.initial)), float(pg.graph.error(values))
    if not math.isfinite(final_error):
        raise JlawError(
            f"{pg.path}: iSAM2 gave a non-finite error ({final_error}); check the file's information matrices"
        )
    return values, SolveReport(
        method="isam2",
        iterations=len(smoother.step_seconds) + int(final_updates),
        initial_error=initial_error,
        final_error=final_error,
        seconds=seconds,
        converged=True,
        step_seconds=list(smoother.step_seconds),
    )


def place_pending(pending_keys, pending_factors, added, estimate, initial, is3d) -> dict | None:
    """Initial values for the pending poses, or None if some of them are not yet connected to
    the poses already in the solver (or to a unary prior)."""
    pend = set(pending_keys)
    placed: dict[int, object] = {}
    adj: dict[int, list[tuple[int, object, bool]]] = {k: [] for k in pend}
    for f in pending_factors:
        fk = [int(x) for x in f.keys()]
        if len(fk) == 1:
            if fk[0] not in placed:
                placed[fk[0]] = value_at(initial, fk[0], is3d)
            continue
        m = relative_pose(f) if len(fk) == 2 else None
        for x in fk:
            if x not in pend:
                continue
            for y in fk:
                if y != x:
                    # x = y * m for the edge (y, x); x = y * m^-1 for the edge (x, y)
                    adj[x].append((y, m, (y, x) == (fk[0], fk[-1])))

    def known(n):
        return n in placed or n in added

    grew = True
    while grew and len(placed) < len(pend):
        grew = False
        for k in sorted(pend - placed.keys()):
            cands = [(n, m, fwd) for n, m, fwd in adj[k] if known(n)]
            if not cands:
                continue
            n, m, fwd = max(cands, key=lambda c: c[0])
            if m is None:  # a factor without a relative pose: fall back to the graph's own guess
                placed[k] = value_at(initial, k, is3d)
            else:
                base = placed[n] if n in placed else estimate(n)
                placed[k] = base.compose(m if fwd else m.inverse())
            grew = True
    return placed if len(placed) == len(pend) else None


__all__ = ["solve_batch", "solve_isam2", "place_pending"]
