"""The baselines the paper compares J-LAW against.

- `joint`: direct LM over X and Z together (the ill-conditioned case the
  paper's alternating scheme avoids);
- `open_loop`: z_{t+1} = P(z_t, a_t) from z_0, no correction;
- `pose_only`: the pose graph alone, latents read off the decoder, z_t = h(x_t);
- `lbfgs` (from `jlaw_gtsam.solvers.lbfgs`): torch L-BFGS with strong Wolfe line
  search on the same objective (the paper's own solver); ``joint(..., solver="lbfgs")``
  is the paper's joint L-BFGS baseline.
"""

from __future__ import annotations

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_vector
from jlaw_gtsam.factors.evaluation import predict_latents
from jlaw_gtsam.solvers.alternating import BlockSplit
from jlaw_gtsam.solvers.lbfgs import lbfgs
from jlaw_gtsam.solvers.lm import LMParams, optimize
from jlaw_gtsam.solvers.report import SolveReport

JOINT_SOLVERS = ("lm", "lbfgs")


def joint(
    graph, initial, params: LMParams | None = None, solver: str = "lm", **kwargs
) -> tuple[gtsam.Values, SolveReport]:
    """Direct joint optimization of poses and latents: LM on the whole graph, or (``solver="lbfgs"``) the
    paper's L-BFGS with strong Wolfe line search (``kwargs`` then go to `lbfgs`)."""
    if solver not in JOINT_SOLVERS:
        raise JlawError(f"solver must be one of {JOINT_SOLVERS}, got {solver!r}")
    if solver == "lbfgs":
        est, rep = lbfgs(graph, initial, **kwargs)
        rep.method = "joint-lbfgs"
        return est, rep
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
