"""Noise of a learned factor from its held-out residuals: per-dimension sigmas that do not overcount.

A learned term such as Φ_couple (z_t - h(x_t)) enters the graph once per frame. Its residuals on frames the
network was not fitted on give the spread of each dimension, but they are not independent from frame to frame:
an h that is off in one part of a room is off by nearly the same amount on every frame there. Weighting N such
factors as N independent measurements then tells the graph it knows the pose N / tau times better than it does
(tau: the residual's integrated autocorrelation time, in frames), and the poses follow h's bias. So each
dimension's sigma is its held-out RMS times sqrt(tau): the information of the whole run is that of the N / tau
effectively independent frames it holds. This is the classical variance inflation for correlated measurements.

`calibrated_sigmas` does this from residual runs (one array per held-out sequence, in time order).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from jlaw_gtsam.core.errors import JlawError


def autocorrelation_time(runs: Sequence[np.ndarray], max_lag: int | None = None) -> np.ndarray:
    """Per dimension, tau = 1 + 2 sum_k rho_k over lags k = 1.. until the first pair of lags whose sum is not
    positive (Geyer's initial positive sequence), from runs (T_i, D) pooled; tau >= 1."""
    runs = [np.asarray(r, dtype=float) for r in runs if len(r) >= 3]
    if not runs:
        raise JlawError("the autocorrelation time needs a run of at least 3 residuals")
    D = runs[0].shape[1]
    centred = [r - r.mean(axis=0) for r in runs]
    longest = max(len(c) for c in centred)
    max_lag = min(int(max_lag or longest // 2), longest - 1)
    num = np.zeros((max_lag + 1, D))
    cnt = np.zeros((max_lag + 1, 1))
    for c in centred:  # lagged products of each run by FFT (zero-padded: no wrap-around)
        n = len(c)
        f = np.fft.rfft(c, n=2 * n, axis=0)
        acov = np.fft.irfft(f * np.conj(f), n=2 * n, axis=0)[: min(n, max_lag + 1)]
        num[: len(acov)] += acov
        cnt[: len(acov), 0] += n - np.arange(len(acov))
    cov = num / np.maximum(cnt, 1)
    rho = cov / np.where(cov[0] > 0, cov[0], 1.0)
    pairs = rho[1:max_lag:2] + rho[2 : max_lag + 1 : 2]  # (K, D): lags (1, 2), (3, 4), ...
    keep = np.cumprod(pairs > 0, axis=0).astype(bool)  # up to the first pair that is not positive
    return np.maximum(1.0, 1.0 + 2.0 * np.where(keep, pairs, 0.0).sum(axis=0))


@dataclass
class Calibration:
    rms: np.ndarray  # (D,) held-out RMS per dimension
    tau: np.ndarray  # (D,) integrated autocorrelation time in frames
    sigmas: np.ndarray  # (D,) rms * sqrt(tau)
    frames: int

    def as_dict(self) -> dict:
        return {
            "rms": self.rms.tolist(),
            "tau": self.tau.tolist(),
            "sigmas": self.sigmas.tolist(),
            "frames": int(self.frames),
        }


def calibrated_sigmas(runs: Sequence[np.ndarray], floor: float = 1e-6) -> Calibration:
    """Per-dimension sigmas of a learned factor from its held-out residual runs (see the module docstring)."""
    runs = [np.asarray(r, dtype=float) for r in runs]
    if not runs or any(r.ndim != 2 for r in runs) or len({r.shape[1] for r in runs}) != 1:
        raise JlawError("residual runs must be arrays (T_i, D) with one D")
    if not all(np.isfinite(r).all() for r in runs):
        raise JlawError("residuals contain NaN or Inf")
    allr = np.concatenate(runs)
    rms = np.sqrt(np.mean(allr**2, axis=0))
    tau = autocorrelation_time(runs)
    return Calibration(rms, tau, np.maximum(rms * np.sqrt(tau), floor), len(allr))


def choose_scale(validation_error: dict[float, float]) -> float:
    """The information scale s (sigma / sqrt(s)) of a learned term with the lowest validation error; the grid must
    hold s = 0 (the term left out), so a term that does not help on validation is not used; ties go to the smaller
    scale."""
    if 0.0 not in validation_error:
        raise JlawError("the grid of coupling scales must hold 0 (no coupling), so that it is compared against")
    bad = [s for s, e in validation_error.items() if s < 0 or not np.isfinite(e)]
    if bad:
        raise JlawError(f"scales must be >= 0 with finite validation errors, got {bad}")
    return float(min(validation_error, key=lambda s: (validation_error[s], s)))


__all__ = ["autocorrelation_time", "calibrated_sigmas", "choose_scale", "Calibration"]
