"""Held-out residual calibration: per-dimension sigmas inflated by the residual's autocorrelation time."""

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.factors.calibration import autocorrelation_time, calibrated_sigmas


def ar1(phi: float, n: int, dims: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    e = rng.standard_normal((n, dims))
    x = np.zeros_like(e)
    for t in range(1, n):
        x[t] = phi * x[t - 1] + e[t]
    return x


@pytest.mark.parametrize("phi", [0.0, 0.5, 0.9])
def test_autocorrelation_time_of_an_ar1_run_is_its_closed_form(phi):
    x = ar1(phi, 40000, 2, seed=3)
    tau = autocorrelation_time([x[:20000], x[20000:]])
    expected = (1 + phi) / (1 - phi)  # sum over all lags of phi^|k|
    np.testing.assert_allclose(tau, expected, rtol=0.15, atol=0.15)


def test_sigmas_are_rms_times_sqrt_tau_per_dimension():
    rng = np.random.default_rng(0)
    slow = ar1(0.9, 20000, 1, seed=1) * 0.3
    white = rng.standard_normal((20000, 1)) * 2.0
    cal = calibrated_sigmas([np.hstack([slow, white])])
    np.testing.assert_allclose(cal.rms, [np.sqrt(np.mean(slow**2)), np.sqrt(np.mean(white**2))], rtol=1e-12)
    np.testing.assert_allclose(cal.sigmas, cal.rms * np.sqrt(cal.tau), rtol=1e-12)
    assert cal.tau[0] > 10 and cal.tau[1] < 1.2  # the slow dimension's sigma is inflated, the white one's not


def test_inflated_sigma_makes_the_mean_of_a_correlated_run_honest():
    """Over many runs, the error of the mean of one run's residuals matches sigma / sqrt(T) with the inflated
    sigma (the information the graph is told it has), and not with the raw RMS."""
    T, runs = 400, 300
    means = []
    for k in range(runs):
        x = ar1(0.8, T, 1, seed=100 + k)
        means.append(x.mean())
    x_all = [ar1(0.8, T, 1, seed=100 + k) for k in range(20)]
    cal = calibrated_sigmas(x_all)
    claimed = cal.sigmas[0] / np.sqrt(T)
    raw = cal.rms[0] / np.sqrt(T)
    actual = np.std(means)
    assert abs(claimed / actual - 1) < 0.25
    assert raw / actual < 0.5  # the uninflated sigma is over twice too confident


def test_bad_residuals_are_refused():
    with pytest.raises(JlawError, match="NaN"):
        calibrated_sigmas([np.array([[0.0], [np.nan], [1.0]])])
    with pytest.raises(JlawError, match="one D"):
        calibrated_sigmas([np.zeros((5, 2)), np.zeros((5, 3))])
    with pytest.raises(JlawError, match="at least 3"):
        autocorrelation_time([np.zeros((2, 1))])
