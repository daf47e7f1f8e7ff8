"""Timing and memory measurement: medians over repeats, methods interleaved round by round.

The machine the numbers in docs/benchmarks.md come from is a shared 2-core
CPU, so absolute times drift with other people's load. Every comparison here
is therefore made inside one process, with the methods run in turn in each
round (a load spike then hits all of them alike), and reported as a median.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Timing:
    """Wall-clock (and CPU) seconds of each run, and what the last run returned."""

    runs: list[float] = field(default_factory=list)
    result: Any = None
    cpu_runs: list[float] = field(default_factory=list)

    @property
    def median(self) -> float:
        return float(np.median(self.runs)) if self.runs else float("nan")

    @property
    def cpu_median(self) -> float:
        """CPU seconds of this process (all threads): on a shared machine, less noisy than wall time."""
        return float(np.median(self.cpu_runs)) if self.cpu_runs else float("nan")

    @property
    def n(self) -> int:
        return len(self.runs)


def time_call(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def interleaved(
    fns: dict[str, Callable[[], Any]], repeats: int, budget_s: float = float("inf"), warmup: bool = False
) -> dict[str, Timing]:
    """Run every function once per round for ``repeats`` rounds; returns a `Timing` per name.

    A function whose first run took longer than ``budget_s`` is not run again
    (its median is then over fewer runs; `Timing.n` says how many).
    ``warmup`` runs each function once, untimed, first.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if warmup:
        for fn in fns.values():
            fn()
    out = {name: Timing() for name in fns}
    for r in range(repeats):
        for name, fn in fns.items():
            t = out[name]
            if r and t.runs and t.runs[0] > budget_s:
                continue
            c0 = time.process_time()
            seconds, t.result = time_call(fn)
            t.cpu_runs.append(time.process_time() - c0)
            t.runs.append(seconds)
    return out


def percentile(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


def current_rss_bytes() -> int:
    """Resident set size of this process now (Linux /proc; falls back to the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return peak_rss_bytes()


def peak_rss_bytes() -> int:
    """Peak resident set size of this process so far (ru_maxrss is KiB on Linux)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class RssSampler:
    """Peak resident memory above a baseline, sampled whenever `sample` is called (C++ allocations included)."""

    def __init__(self):
        self.baseline = current_rss_bytes()
        self.peak = self.baseline

    def sample(self) -> None:
        rss = current_rss_bytes()
        if rss > self.peak:
            self.peak = rss

    @property
    def peak_increase_mb(self) -> float:
        return (self.peak - self.baseline) / 2**20
