"""Per-step latency and memory of `IncrementalSmoother` (iSAM2, optionally fixed-lag) on a latent chain.

Each step adds one latent z_t with its robust observation prior and the MLP
transition factor from z_{t-1} (a `TransitionFactor`: the smoother linearizes
it in batch and hands it to iSAM2 as a linear container, swapped when iSAM2
relinearizes one of its variables). ``step`` returns what is new or changed
(its default); the new latent starts at the prediction from the previous
estimate, computed outside the timed step. At the end, `finish` solves the
whole chain to the batch optimum (timed) and its objective is compared with
batch LM's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.bench.timing import RssSampler, current_rss_bytes, percentile
from jlaw_gtsam.core.keys import Z
from jlaw_gtsam.factors.evaluation import predict_latents
from jlaw_gtsam.solvers.incremental import DEFAULT_RELINEARIZE_THRESHOLD, IncrementalSmoother
from jlaw_gtsam.solvers.lm import LMParams, optimize

#: the steps the issue's latency target is about
TARGET_WINDOW = (900, 1000)


@dataclass
class SmootherConfig:
    lag: float | None = None
    relinearize_threshold: float = DEFAULT_RELINEARIZE_THRESHOLD
    relinearize_skip: int = 1

    @property
    def name(self) -> str:
        mode = "iSAM2" if self.lag is None else f"fixed-lag {self.lag:g}"
        default = " (default)" if self.relinearize_threshold == DEFAULT_RELINEARIZE_THRESHOLD else ""
        return f"{mode}, relin. threshold {self.relinearize_threshold:g}{default}, skip {self.relinearize_skip}"


@dataclass
class SmootherRun:
    config: SmootherConfig
    spec: ChainSpec
    step_seconds: np.ndarray
    peak_mb: float
    step_cpu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    checkpoints: dict[int, tuple[float, float]] = field(default_factory=dict)  # T -> (median s, p95 s)
    cpu_checkpoints: dict[int, tuple[float, float]] = field(default_factory=dict)  # the same in CPU seconds
    rss_mb: dict[int, float] = field(default_factory=dict)  # T -> resident memory above the start, MB
    relinearized_per_step: float = 0.0
    swapped_per_step: float = 0.0
    online_error: float | None = None  # objective at the online estimate (no lag only)
    final_error: float | None = None  # objective after finish() (no lag only)
    finish_seconds: float | None = None
    batch_error: float | None = None  # the batch LM optimum of the same graph

    @property
    def total_seconds(self) -> float:
        return float(self.step_seconds.sum())

    def window(self, lo: int, hi: int, cpu: bool = False) -> tuple[float, float] | None:
        """(median, p95) of steps lo..hi-1, or None when the run is shorter."""
        xs = self.step_cpu if cpu else self.step_seconds
        if len(xs) < hi:
            return None
        w = xs[lo:hi]
        return float(np.median(w)), percentile(w, 95)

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
    lat, cpu = np.zeros(T), np.zeros(T)
    rss: dict[int, float] = {}
    prev = None
    for t in range(T):
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        factors.add(graph.at(t))
        if t == 0:
            guess = problem.targets[0]
        else:
            factors.add(graph.at(T + t - 1))
            guess = predict_latents(problem.predictor, prev[None], problem.actions[t - 1][None], False)[0][0]
        values.insert(Z(t), guess)
        c0, t0 = time.process_time(), time.perf_counter()
        est = smoother.step(factors, values)
        lat[t], cpu[t] = time.perf_counter() - t0, time.process_time() - c0
        prev = est.atVector(Z(t))
        sampler.sample()
        if t + 1 in checkpoints:
            rss[t + 1] = (current_rss_bytes() - sampler.baseline) / 2**20
    run = SmootherRun(config, spec, lat, sampler.peak_increase_mb, step_cpu=cpu, rss_mb=rss)
    run.relinearized_per_step = float(np.mean(smoother.relinearized)) if smoother.relinearized else 0.0
    run.swapped_per_step = float(np.mean(smoother.swapped)) if smoother.swapped else 0.0
    for c in checkpoints:
        if c <= T:
            w = window(T, c)
            run.checkpoints[c] = (float(np.median(lat[w])), percentile(lat[w], 95))
            run.cpu_checkpoints[c] = (float(np.median(cpu[w])), percentile(cpu[w], 95))
    if config.lag is None:
        run.online_error = float(graph.error(smoother.estimate()))
        t0 = time.perf_counter()
        final = smoother.finish()
        run.finish_seconds = time.perf_counter() - t0
        run.final_error = float(graph.error(final))
        if batch_reference:
            _, rep = optimize(graph, problem.initial, LMParams())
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
