"""Held-out residual calibration: per-dimension sigmas inflated by the residual's autocorrelation time."""

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.factors.calibration import autocorrelation_time, calibrated_sigmas, choose_scale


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


# ---------------------------------------------------------------- a coupling with a deliberately poor h


def chain_outage_error(z, obs_until, h, coupling_sigma, pred_sigma=0.1, obs_sigma=0.05, rng=None):
    """MAP of a linear latent chain (random-walk prior of pred_sigma, observations up to ``obs_until``, coupling
    to ``h`` with ``coupling_sigma`` (None: none) on the outage frames); RMS error over the outage. Dense least
    squares: the closed form of this Gaussian graph."""
    T, D = z.shape
    obs = z[:obs_until] + obs_sigma * rng.standard_normal((obs_until, D))
    rows, rhs = [], []
    for t in range(T - 1):  # (z_t+1 - z_t) / pred_sigma
        r = np.zeros(T)
        r[t], r[t + 1] = -1 / pred_sigma, 1 / pred_sigma
        rows.append(r)
        rhs.append(np.zeros(D))
    for t in range(obs_until):
        r = np.zeros(T)
        r[t] = 1 / obs_sigma
        rows.append(r)
        rhs.append(obs[t] / obs_sigma)
    A, b = np.array(rows), np.array(rhs)
    est = np.zeros_like(z)
    for d in range(D):
        Ad, bd = A, b[:, d]
        if coupling_sigma is not None:
            s = np.broadcast_to(np.asarray(coupling_sigma, float), (D,))[d]
            C = np.eye(T)[obs_until:] / s
            Ad, bd = np.vstack([A, C]), np.r_[bd, h[obs_until:, d] / s]
        est[:, d] = np.linalg.lstsq(Ad, bd, rcond=None)[0]
    return float(np.sqrt(np.mean((est[obs_until:] - z[obs_until:]) ** 2)))


def episode(seed, h_bias_std, h_phi, T=60, D=2):
    rng = np.random.default_rng(seed)
    z = np.cumsum(0.1 * rng.standard_normal((T, D)), axis=0)
    h = z + h_bias_std * ar1(h_phi, T, D, seed + 10_000) * np.sqrt(1 - h_phi**2)  # unit-variance AR(1) bias
    return z, h, rng


@pytest.mark.parametrize("quality", ["useless", "poor", "good"])
def test_calibrated_coupling_chosen_on_validation_never_raises_the_error(quality):
    """useless: h's error is a slow drift of 3x the outage's own uncertainty; poor: 1x; good: small white noise."""
    bias, phi = {"useless": (3.0, 0.99), "poor": (1.0, 0.95), "good": (0.08, 0.0)}[quality]
    poor = quality != "good"
    cut = 40
    val = [episode(s, bias, phi) for s in range(20)]
    cal = calibrated_sigmas([h - z for z, h, _ in val])
    scales = (0.0, 0.1, 0.3, 1.0, 3.0)

    def mean_error(eps, sigma_of):
        return float(np.mean([chain_outage_error(z, cut, h, sigma_of, rng=r) for z, h, r in eps]))

    def at(eps, s):
        return mean_error(eps, None if s == 0 else cal.sigmas / np.sqrt(s))

    chosen = choose_scale({s: at([episode(k, bias, phi) for k in range(20)], s) for s in scales})
    test = lambda: [episode(100 + k, bias, phi) for k in range(40)]  # noqa: E731 (same draws each call)
    none, picked = at(test(), 0.0), at(test(), chosen)
    raw = mean_error(test(), cal.rms)  # the held-out RMS as sigma, every frame as independent
    if poor:
        assert raw > 1.2 * none  # the uncalibrated coupling follows h's bias
        assert at(test(), 1.0) < raw  # inflating by the autocorrelation time removes most of the damage
        assert picked <= none  # chosen on validation, against no coupling
    else:
        assert chosen > 0 and picked < 0.8 * none  # a good h is used, and helps


def test_choose_scale_needs_no_coupling_in_its_grid():
    assert choose_scale({0.0: 1.0, 1.0: 0.5, 3.0: 0.5}) == 1.0
    assert choose_scale({0.0: 0.4, 1.0: 0.5}) == 0.0
    with pytest.raises(JlawError, match="must hold 0"):
        choose_scale({1.0: 0.5})
