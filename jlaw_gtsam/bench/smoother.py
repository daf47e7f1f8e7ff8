"""Per-step latency and memory of `IncrementalSmoother` (iSAM2, optionally fixed-lag) on a latent chain.

Each step adds one latent z_t with its robust observation prior and the MLP
transition factor from z_{t-1}: a `TransitionFactor`, i.e. a
``gtsam.CustomFactor`` whose Jacobian torch computes per factor (iSAM2 calls
it once per (re)linearization). The new latent starts at the prediction from
the previous estimate, computed outside the timed step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.bench.timing import RssSampler, percentile
from jlaw_gtsam.core.keys import Z
from jlaw_gtsam.factors.evaluation import predict_latents
from jlaw_gtsam.solvers.incremental import IncrementalSmoother
from jlaw_gtsam.solvers.lm import LMParams, optimize


@dataclass
class SmootherConfig:
    lag: float | None = None
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1

    @property
    def name(self) -> str:
        mode = "iSAM2" if self.lag is None else f"fixed-lag {self.lag:g}"
        return f"{mode}, relin. threshold {self.relinearize_threshold:g}, skip {self.relinearize_skip}"


@dataclass
class SmootherRun:
    config: SmootherConfig
    spec: ChainSpec
    step_seconds: np.ndarray
    peak_mb: float
    checkpoints: dict[int, tuple[float, float]] = field(default_factory=dict)  # T -> (median s, p95 s)
    final_error: float | None = None  # objective of the whole graph at the smoother's estimate (no lag only)
    batch_error: float | None = None  # the batch LM optimum of the same graph

    @property
    def total_seconds(self) -> float:
        return float(self.step_seconds.sum())

    def growth_ms_per_1000_steps(self) -> float:
        """Slope of a straight line through the per-step latency (ms per 1,000 steps): ~0 when flat."""
        n = len(self.step_seconds)
        if n < 20:
            return float("nan")
        t = np.arange(n)
        lat = self.step_seconds * 1e3
        keep = lat <= np.percentile(lat, 95)  # relinearization spikes would dominate a least-squares slope
        return float(np.polyfit(t[keep], lat[keep], 1)[0] * 1000)


def window(n: int, c: int) -> slice:
    """The steps summarised at checkpoint c: the last tenth before it (at least 50 steps)."""
    w = max(50, c // 10)
    return slice(max(0, c - w), min(c, n))


def run_smoother(
    spec: ChainSpec, config: SmootherConfig, checkpoints=(250, 500, 1000, 2000), batch_reference: bool = False
) -> SmootherRun:
    problem = make_problem(spec)
    graph = problem.learned_graph()  # factors 0..T-1: observation priors; T..2T-2: transitions
    T = spec.T
    smoother = IncrementalSmoother(
        relinearize_threshold=config.relinearize_threshold, relinearize_skip=config.relinearize_skip, lag=config.lag
    )
    sampler = RssSampler()
    lat = np.zeros(T)
    est = None
    for t in range(T):
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        factors.add(graph.at(t))
        if t == 0:
            guess = problem.targets[0]
        else:
            factors.add(graph.at(T + t - 1))
            guess = predict_latents(
                problem.predictor, est.atVector(Z(t - 1))[None], problem.actions[t - 1][None], False
            )[0][0]
        values.insert(Z(t), guess)
        t0 = time.perf_counter()
        est = smoother.step(factors, values)
        lat[t] = time.perf_counter() - t0
        sampler.sample()
    run = SmootherRun(config, spec, lat, sampler.peak_increase_mb)
    for c in checkpoints:
        if c <= T:
            w = lat[window(T, c)]
            run.checkpoints[c] = (float(np.median(w)), percentile(w, 95))
    if config.lag is None:
        run.final_error = float(graph.error(est))
        if batch_reference:
            _, rep = optimize(graph, problem.initial, LMParams(linear_solver="auto"))
            run.batch_error = rep.final_error
    return run


def callback_seconds(spec: ChainSpec, repeats: int = 20) -> float:
    """Median time of one transition CustomFactor's ``linearize`` (the per-factor torch path), in seconds."""
    problem = make_problem(ChainSpec(T=8, D=spec.D, action_dim=spec.action_dim, hidden=spec.hidden, seed=spec.seed))
    factor = problem.learned_graph().at(8)
    factor.linearize(problem.initial)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        factor.linearize(problem.initial)
        runs.append(time.perf_counter() - t0)
    return float(np.median(runs))
