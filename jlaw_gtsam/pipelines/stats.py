"""Interval estimates for the experiments' paired comparisons.

Windows cut from one episode (or scene) overlap and share its dynamics, so they are not independent:
resampling windows gives intervals far too narrow. `bootstrap_ci` therefore takes the *units* of
independence (the episode or scene of every value) and resamples those (a cluster bootstrap): each draw
picks units with replacement and takes the mean over all values of the units drawn.
"""

from __future__ import annotations

import numpy as np


def bootstrap_ci(
    diff, n_boot: int = 2000, seed: int = 0, level: float = 0.95, units=None
) -> tuple[float, float, float]:
    """Mean of paired differences and its percentile bootstrap interval.

    ``units``: one label per value (e.g. the episode of each window); the bootstrap then resamples units
    (cluster bootstrap). Without it every value is its own unit. Non-finite values are dropped.
    """
    d = np.asarray(diff, float)
    u = np.arange(len(d)) if units is None else np.asarray(units)
    if u.shape != d.shape:
        raise ValueError(f"units must have one label per value, got {u.shape} for {d.shape}")
    keep = np.isfinite(d)
    d, u = d[keep], u[keep]
    if not len(d):
        return float("nan"), float("nan"), float("nan")
    _, idx = np.unique(u, return_inverse=True)
    sums = np.bincount(idx, weights=d)
    counts = np.bincount(idx).astype(float)
    rng = np.random.default_rng(seed)
    draw = rng.integers(0, len(sums), (n_boot, len(sums)))
    means = sums[draw].sum(axis=1) / counts[draw].sum(axis=1)
    a = (1 - level) / 2
    return float(d.mean()), float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def bootstrap_reduction_ci(
    num, den, units, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """``1 - sum(num) / sum(den)`` (a relative reduction over all values) and its cluster-bootstrap interval
    (units resampled with replacement). Pairs where either is non-finite are dropped."""
    n, d, u = np.asarray(num, float), np.asarray(den, float), np.asarray(units)
    if not n.shape == d.shape == u.shape:
        raise ValueError(f"num, den and units must have the same shape, got {n.shape}, {d.shape}, {u.shape}")
    keep = np.isfinite(n) & np.isfinite(d)
    n, d, u = n[keep], d[keep], u[keep]
    if not len(n) or d.sum() == 0:
        return float("nan"), float("nan"), float("nan")
    _, idx = np.unique(u, return_inverse=True)
    sn, sd = np.bincount(idx, weights=n), np.bincount(idx, weights=d)
    draw = np.random.default_rng(seed).integers(0, len(sn), (n_boot, len(sn)))
    with np.errstate(invalid="ignore", divide="ignore"):
        stats = 1 - sn[draw].sum(axis=1) / sd[draw].sum(axis=1)
    stats = stats[np.isfinite(stats)]
    a = (1 - level) / 2
    return float(1 - n.sum() / d.sum()), float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


def unit_count(units) -> int:
    """Number of distinct units (episodes, scenes) behind an interval."""
    return int(len(np.unique(np.asarray(units))))


__all__ = ["bootstrap_ci", "bootstrap_reduction_ci", "unit_count"]
