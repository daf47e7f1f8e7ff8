"""The baselines the paper compares J-LAW against.

- `joint`: direct LM over X and Z together (the ill-conditioned case the
  paper's alternating scheme avoids);
- `open_loop`: z_{t+1} = P(z_t, a_t) from z_0, no correction;
- `pose_only`: the pose graph alone, latents read off the decoder, z_t = h(x_t);
- `lbfgs`: torch L-BFGS with strong Wolfe line search on the same objective
  (the paper's own solver), gradients from the batched linearization.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import POSE_CHAR, key_char
from jlaw_gtsam.core.validation import check_vector
from jlaw_gtsam.factors.evaluation import predict_latents
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.solvers.alternating import BlockSplit
from jlaw_gtsam.solvers.lm import LMParams, optimize
from jlaw_gtsam.solvers.report import SolveReport


def joint(graph, initial, params: LMParams | None = None, **kwargs) -> tuple[gtsam.Values, SolveReport]:
    """Direct joint optimization of poses and latents (plain LM on the whole graph)."""
    est, rep = optimize(graph, initial, params, **kwargs)
    rep.method = "joint"
    return est, rep


def open_loop(predictor, z0, actions) -> np.ndarray:
    """Roll the predictor forward from z0: returns (T, D) with row 0 = z0 and T = len(actions) + 1."""
    z = check_vector(z0, "z0")
    A = np.asarray(actions, dtype=np.float64)
    if A.ndim != 2:
        raise JlawError(f"actions must have shape (T-1, A), got {A.shape}")
    if not np.all(np.isfinite(A)):
        raise JlawError("actions contain NaN or Inf")
    out = [z]
    for a in A:
        nxt, _ = predict_latents(predictor, out[-1][None], a[None], False)
        if not np.all(np.isfinite(nxt)):
            raise JlawError(f"open-loop rollout diverged to NaN/Inf at step {len(out)}")
        out.append(nxt[0])
    return np.stack(out)


def pose_only(graph, initial, params: LMParams | None = None) -> tuple[gtsam.Values, SolveReport]:
    """Optimize the pose factors alone, then set each coupled latent to h(x_t)."""
    split = BlockSplit(graph)
    est, rep = optimize(split.pose, initial, params, allow_unused=True)
    for rec, h in zip(split.couplings, split.decoded(est)):
        est.insert_or_assign(rec.key_z, h)
    rep.method = "pose_only"
    return est, rep


def lbfgs(
    graph,
    initial,
    max_iterations: int = 200,
    history_size: int = 20,
    tolerance_grad: float = 1e-9,
    tolerance_change: float = 1e-12,
    target_error: float | None = None,
) -> tuple[gtsam.Values, SolveReport]:
    """torch L-BFGS (strong Wolfe) on graph.error over the tangent space at ``initial``.

    Variables are ``initial.retract(delta)``; the gradient at a point is
    ``-A^T b`` of the batched linearization (robust kernels included), mapped to
    ``delta`` through the right Jacobian of the Pose3 exponential.
    """
    t0 = time.perf_counter()
    lin = BatchLinearizer(graph)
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
    if target_error is None:
        opt.step(closure)
    else:  # one iteration at a time so the run can stop at a target objective
        opt.param_groups[0]["max_iter"] = 1
        for _ in range(int(max_iterations)):
            opt.step(closure)
            if state["best"][0] <= target_error:
                break
    best_err, best_d = state["best"]
    est = values_at(best_d if best_d is not None else np.zeros(int(offsets[-1])))
    n_iter = opt.state[opt._params[0]].get("n_iter", 0)
    rep = SolveReport(
        method="lbfgs",
        iterations=int(n_iter),
        initial_error=initial_error,
        final_error=best_err,
        seconds=time.perf_counter() - t0,
        converged=True,
        terms=lin.term_errors(est),
        details={"evaluations": state["evals"]},
    )
    return est, rep
