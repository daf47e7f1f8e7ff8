"""Theseus 0.2.3 Levenberg-Marquardt on exactly the objective `jlaw_gtsam.optimize` solves (optional peer).

The problem is a benchmark latent chain (`jlaw_gtsam.bench.problems`): latents
z_0..z_{T-1} of dimension D, MLP transitions ``z_{t+1} - P(z_t, a_t)``
(Gaussian, sigma ``trans_sigma``) and a Cauchy-robust observation prior
``z_t - target_t`` (sigma ``obs_sigma``, Cauchy scale ``c`` on the whitened
norm) on every latent. The Theseus objective is built from the same
`Problem` (the same network object, actions, targets, noise and initial
values):

- observation: ``th.Difference(z_t, target_t, ScaleCostWeight(1/obs_sigma))``
  inside a ``th.RobustCostFunction`` with `cauchy_loss` and radius ``c^2``:
  Theseus puts ``loss(||w e||^2)`` where GTSAM puts ``2 rho(||w e||)``; with
  ``loss(x) = r log1p(x / r)`` and ``r = c^2``, ``0.5 loss(x) = c^2/2 log(1 +
  x/c^2)`` is GTSAM's Cauchy ``rho``, and the linearization weight
  ``1/(1 + x/r)`` is GTSAM's Cauchy weight (Theseus 0.2.3 has no Cauchy loss);
- transition: one ``th.AutoDiffCostFunction`` per step sharing one error
  function (Theseus vectorizes cost functions of one schema), Jacobians by
  Theseus's default ``vmap(jacrev)``;
- solver: ``th.LevenbergMarquardt(objective, th.CholmodSparseSolver,
  vectorize=True)`` with the same relative / absolute tolerances as
  `jlaw_gtsam.LMParams` (1e-5). Theseus 0.2.3's CHOLMOD path has a fixed
  damping (default 1e-3) and takes every step.

Both solutions are scored by the same function (GTSAM's ``graph.error`` of the
learned graph). Theseus needs ``pip install -e ".[peers]"`` after the system
library (see docs/benchmarks.md); `available` says whether it imports.
"""

from __future__ import annotations

import importlib.util
import math
import time

import gtsam
import numpy as np
import torch

from jlaw_gtsam.bench.problems import Problem
from jlaw_gtsam.core.keys import Z

INSTALL_HINT = (
    "Theseus is an optional peer: apt-get install libsuitesparse-dev, then pip install cython numpy, then "
    "pip install --no-build-isolation 'scikit-sparse<0.5', then pip install -e '.[peers]' (docs/benchmarks.md)"
)


def available() -> bool:
    """Whether Theseus (and its CHOLMOD binding) can be imported here."""
    return importlib.util.find_spec("theseus") is not None and importlib.util.find_spec("sksparse") is not None


def cauchy_loss() -> type:
    """A Cauchy ``th.RobustLoss``: ``loss(x) = r log1p(x / r)``, ``loss'(x) = 1 / (1 + x / r)``."""
    import theseus as th

    class CauchyLoss(th.RobustLoss):
        @staticmethod
        def _evaluate_impl(x: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
            return radius * torch.log1p(x / radius)

        @staticmethod
        def _linearize_impl(x: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
            return 1.0 / (1.0 + x / radius)

    return CauchyLoss


class TheseusChain:
    """The Theseus objective and LM optimizer of one benchmark `Problem` (latent chain, no poses)."""

    def __init__(
        self, problem: Problem, damping: float = 1e-3, max_iterations: int = 100, tolerance: float = 1e-5
    ) -> None:
        import theseus as th

        spec = problem.spec
        if spec.poses:
            raise ValueError("TheseusChain builds latent chains only (spec.poses=False)")
        self.problem = problem
        T, D = spec.T, spec.D
        dt = torch.float64
        self.damping = float(damping)
        scale = 2.0 * math.sqrt(D) if spec.cauchy_scale is None else spec.cauchy_scale
        init = np.stack([problem.initial.atVector(Z(t)) for t in range(T)])
        self.initial = {f"z{t}": torch.as_tensor(init[t : t + 1], dtype=dt).clone() for t in range(T)}
        self.z = [th.Vector(tensor=self.initial[f"z{t}"].clone(), name=f"z{t}") for t in range(T)]
        obj = th.Objective(dtype=dt)
        loss = cauchy_loss()
        log_r = th.Variable(torch.tensor([[math.log(scale * scale)]], dtype=dt), name="log_cauchy_radius")
        w_obs = th.ScaleCostWeight(torch.tensor(1.0 / spec.obs_sigma, dtype=dt), name="w_obs")
        for t in range(T):
            target = th.Vector(tensor=torch.as_tensor(problem.targets[t : t + 1], dtype=dt), name=f"target{t}")
            cost = th.Difference(self.z[t], target, w_obs, name=f"obs{t}")
            obj.add(th.RobustCostFunction(cost, loss, log_r, name=f"robust_obs{t}"))
        net = problem.predictor

        def err_fn(optim_vars, aux_vars):
            z0, z1 = optim_vars[0].tensor, optim_vars[1].tensor
            return z1 - net(z0, aux_vars[0].tensor)

        w_tr = th.ScaleCostWeight(torch.tensor(1.0 / problem.trans_sigma, dtype=dt), name="w_trans")
        for t in range(T - 1):
            a = th.Variable(torch.as_tensor(problem.actions[t : t + 1], dtype=dt), name=f"a{t}")
            obj.add(
                th.AutoDiffCostFunction(
                    [self.z[t], self.z[t + 1]],
                    err_fn,
                    D,
                    aux_vars=[a],
                    cost_weight=w_tr,
                    name=f"trans{t}",
                    autograd_mode="vmap",
                )
            )
        self.objective = obj
        self.optimizer = th.LevenbergMarquardt(
            obj,
            th.CholmodSparseSolver,
            vectorize=True,
            max_iterations=max_iterations,
            step_size=1.0,
            rel_err_tolerance=tolerance,
            abs_err_tolerance=tolerance,
        )

    def solve(self) -> tuple[int | None, str]:
        """Reset to the initial values and run LM; returns (iterations, status)."""
        self.objective.update({k: v.clone() for k, v in self.initial.items()})
        with torch.no_grad():
            info = self.optimizer.optimize(damping=self.damping, track_err_history=True, verbose=False)
        its = int(info.converged_iter[0])
        return (its if its >= 0 else None), str(info.status[0])

    def solution(self) -> gtsam.Values:
        """The current Theseus variables as a gtsam.Values (scored with GTSAM's ``graph.error``)."""
        v = gtsam.Values()
        for t, var in enumerate(self.z):
            v.insert(Z(t), var.tensor.detach().numpy()[0].astype(np.float64))
        return v


def time_theseus(problem: Problem, repeats: int) -> dict:
    """Build, warm up and time Theseus LM on ``problem`` (median of ``repeats`` solves) and score its result."""
    t0 = time.perf_counter()
    chain = TheseusChain(problem)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    chain.solve()  # warm-up: torch's lazy imports, Theseus's first vectorization, CHOLMOD's analysis
    warm_s = time.perf_counter() - t0
    runs = []
    its, status = None, ""
    for _ in range(repeats):
        t0 = time.perf_counter()
        its, status = chain.solve()
        runs.append(time.perf_counter() - t0)
    graph = problem.learned_graph()
    return {
        "seconds": float(np.median(runs)),
        "runs": runs,
        "iterations": its,
        "status": status,
        "objective": float(graph.error(chain.solution())),
        "build_s": build_s,
        "warmup_s": warm_s,
        "solver": chain,
    }


__all__ = ["INSTALL_HINT", "available", "cauchy_loss", "TheseusChain", "time_theseus"]
