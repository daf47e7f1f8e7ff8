"""What every solver returns next to its gtsam.Values."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SolveReport:
    method: str
    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    converged: bool
    terms: dict[str, float] = field(default_factory=dict)
    history: list[float] = field(default_factory=list)
    details: dict = field(default_factory=dict)

    def summary(self) -> str:
        terms = ", ".join(f"{k}={v:.4g}" for k, v in sorted(self.terms.items()))
        state = "converged" if self.converged else "stopped"
        return (f"{self.method}: {self.iterations} iterations, error {self.initial_error:.6g} -> "
                f"{self.final_error:.6g} ({state}, {self.seconds:.3f} s) [{terms}]")

    __str__ = summary
