"""torch L-BFGS with strong Wolfe line search on a factor graph's objective (the paper's block solver).

The variables are ``initial.retract(delta)``; the gradient at a point is ``-A^T b`` of the batched
linearization (robust kernels included), mapped to ``delta`` through the right Jacobian of the Pose3
exponential. Used as the whole-problem (joint) baseline and as `alternating`'s ``block_solver="lbfgs"``.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import POSE_CHAR, key_char
from jlaw_gtsam.factors.base import evaluate_records_pullback
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.solvers.report import SolveReport

GRADIENTS = ("pullback", "linearize")


class ObjectiveGradient:
    """``graph.error`` and its gradient in the tangent space at given values, without forming Jacobians of the
    learned factors: native factors through GTSAM's linearization (``-A^T b``), each group of learned factors
    through one forward pass and one reverse-mode pullback of its network (``J^T c`` with the cotangent
    ``c = w(e) W^T W r`` of the whitened, robustly weighted residual), which is what GTSAM's linearization
    would give, at a fraction of the cost of D forward-mode Jacobian columns."""

    def __init__(self, lin: BatchLinearizer):
        self.lin = lin

    def __call__(self, values: gtsam.Values, keys: list[int]) -> tuple[float, dict[int, np.ndarray]]:
        lin = self.lin
        err = float(lin.native.error(values))
        grad: dict[int, np.ndarray] = {}
        if lin.native.size():
            vv = lin.native.linearize(values).gradientAtZero()
            for k in keys:
                if vv.exists(k):
                    grad[k] = np.array(vv.at(k))
        for group in lin.groups:
            res, pull = evaluate_records_pullback(group.records, values)
            noise = group.noise
            wr = noise.whiten(res)
            err += float(noise.losses(wr).sum())
            sw = noise.sqrt_weights(wr)
            u = wr if sw is None else wr * (sw**2)[:, None]
            cot = u * noise.inv_sigma if noise.R is None else np.einsum("bji,bj->bi", noise.R, u)
            for slot, g in enumerate(pull(cot)):
                for rec, gi in zip(group.records, g):
                    k = rec.keys[slot]
                    if k in grad:
                        grad[k] = grad[k] + gi
                    else:
                        grad[k] = np.array(gi, float)
        return err, grad


def lbfgs(
    graph,
    initial,
    max_iterations: int = 200,
    history_size: int = 20,
    tolerance_grad: float = 1e-9,
    tolerance_change: float = 1e-12,
    target_error: float | None = None,
    relative_tolerance: float | None = None,
    gradient: str = "pullback",
) -> tuple[gtsam.Values, SolveReport]:
    """torch L-BFGS (strong Wolfe) on graph.error over the tangent space at ``initial``.

    Variables are ``initial.retract(delta)``; the gradient at a point is
    ``-A^T b`` of the batched linearization (robust kernels included), mapped to
    ``delta`` through the right Jacobian of the Pose3 exponential.

    Stops at ``max_iterations``, when torch's tests on the gradient (``tolerance_grad``, max-abs) or the
    step / objective change (``tolerance_change``) fire, at ``target_error``, or, with
    ``relative_tolerance``, when one iteration lowers the objective by less than that fraction.
    ``report.converged`` is True when it stopped on a tolerance or the target, False at the iteration cap.
    ``gradient``: ``"pullback"`` (`ObjectiveGradient`, reverse mode through the networks) or ``"linearize"``
    (the full batched linearization's ``-A^T b``; the same numbers, slower).
    """
    if gradient not in GRADIENTS:
        raise JlawError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
    t0 = time.perf_counter()
    lin = BatchLinearizer(graph)
    objective = ObjectiveGradient(lin)
    lin.check_values(initial)
    keys = sorted(lin.keys)
    dims = initial.dims()
    offsets = np.cumsum([0] + [dims[k] for k in keys])
    pose_slots = [(i, k) for i, k in enumerate(keys) if key_char(k) == POSE_CHAR]
    extra = [k for k in initial.keys() if k not in lin.keys]
    state = {"evals": 0, "best": (np.inf, None)}

    def values_at(d: np.ndarray) -> gtsam.Values:
        vv = gtsam.VectorValues()
        for i, k in enumerate(keys):
            vv.insert(k, d[offsets[i] : offsets[i + 1]])
        for k in extra:
            vv.insert(k, np.zeros(dims[k]))
        return initial.retract(vv)

    delta = torch.zeros(int(offsets[-1]), dtype=torch.float64, requires_grad=True)

    def closure():
        d = delta.detach().numpy().copy()
        vals = values_at(d)
        if gradient == "pullback":
            err, grad = objective(vals, keys)
            g = np.concatenate([grad[k] if k in grad else np.zeros(dims[k]) for k in keys])
        else:
            err = lin.error(vals)
            grad_vv = lin.linearize(vals).gradientAtZero()
            g = np.concatenate([grad_vv.at(k) for k in keys])
        for i, k in pose_slots:
            sl = slice(offsets[i], offsets[i + 1])
            g[sl] = gtsam.Pose3.ExpmapDerivative(d[sl]).T @ g[sl]
        state["evals"] += 1
        if err < state["best"][0]:
            state["best"] = (err, d)
        delta.grad = torch.from_numpy(g)
        return torch.tensor(err, dtype=torch.float64)

    initial_error = lin.error(initial)
    opt = torch.optim.LBFGS(
        [delta],
        lr=1.0,
        max_iter=int(max_iterations),
        history_size=int(history_size),
        tolerance_grad=tolerance_grad,
        tolerance_change=tolerance_change,
        line_search_fn="strong_wolfe",
    )
    stopped = False
    if target_error is None and relative_tolerance is None:
        opt.step(closure)
    else:  # one iteration at a time so the run can stop at a target objective or a small relative decrease
        opt.param_groups[0]["max_iter"] = 1
        last = initial_error
        for _ in range(int(max_iterations)):
            n_before = opt.state[opt._params[0]].get("n_iter", 0)
            opt.step(closure)
            best = state["best"][0]
            if target_error is not None and best <= target_error:
                stopped = True
                break
            if opt.state[opt._params[0]].get("n_iter", 0) == n_before:
                stopped = True  # torch's own gradient / change tolerance stopped it before an iteration
                break
            if relative_tolerance is not None and last - best <= relative_tolerance * max(abs(last), 1e-300):
                stopped = True
                break
            last = best
    best_err, best_d = state["best"]
    est = values_at(best_d if best_d is not None else np.zeros(int(offsets[-1])))
    n_iter = opt.state[opt._params[0]].get("n_iter", 0)
    converged = stopped or int(n_iter) < int(max_iterations)
    rep = SolveReport(
        method="lbfgs",
        iterations=int(n_iter),
        initial_error=initial_error,
        final_error=best_err,
        seconds=time.perf_counter() - t0,
        converged=bool(converged),
        terms=lin.term_errors(est),
        details={"evaluations": state["evals"]},
    )
    return est, rep
