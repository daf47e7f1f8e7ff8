"""Interval estimates for the experiments' paired comparisons."""

from __future__ import annotations

import numpy as np


def bootstrap_ci(diff, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of paired differences and its percentile bootstrap interval (resampling the given units)."""
    d = np.asarray(diff, float)
    d = d[np.isfinite(d)]
    if not len(d):
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (n_boot, len(d)))].mean(axis=1)
    a = (1 - level) / 2
    return float(d.mean()), float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


__all__ = ["bootstrap_ci"]
