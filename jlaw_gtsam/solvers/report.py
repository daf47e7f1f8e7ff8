"""What every solver returns next to its gtsam.Values: one report type for batch and incremental solves."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field


@dataclass
class SolveReport:
    """``iterations``: LM iterations, alternating rounds, or iSAM2 updates; ``step_seconds``: per-update
    latencies of an incremental solve (empty for batch solves)."""

    method: str
    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    converged: bool
    terms: dict[str, float] = field(default_factory=dict)
    history: list[float] = field(default_factory=list)
    details: dict = field(default_factory=dict)
    step_seconds: list[float] = field(default_factory=list)

    def latency_summary(self) -> dict[str, float]:
        """median / p95 / max of the per-step latencies in seconds (empty dict for batch solves)."""
        if not self.step_seconds:
            return {}
        xs = sorted(self.step_seconds)
        p95 = xs[min(len(xs) - 1, max(0, math.ceil(0.95 * len(xs)) - 1))]
        return {"median": statistics.median(xs), "p95": p95, "max": xs[-1]}

    def summary(self) -> str:
        terms = ", ".join(f"{k}={v:.4g}" for k, v in sorted(self.terms.items()))
        state = "converged" if self.converged else "stopped"
        return (
            f"{self.method}: {self.iterations} iterations, error {self.initial_error:.6g} -> "
            f"{self.final_error:.6g} ({state}, {self.seconds:.3f} s) [{terms}]"
        )

    __str__ = summary
