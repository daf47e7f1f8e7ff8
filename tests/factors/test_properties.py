"""Property-based tests (hypothesis) of factor invariants and of the batch engine."""

import gtsam
import nets
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jlaw_gtsam as jl
from jlaw_gtsam import X, Z
from jlaw_gtsam.factors.noise import scaled
from jlaw_gtsam.linear.linearizer import BatchLinearizer

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
vec = lambda n: st.lists(finite, min_size=n, max_size=n).map(np.array)  # noqa: E731
PRED = nets.MLPPredictor(3, 2, seed=4)
DEC = nets.PoseMLPDecoder(3, seed=5)


@SETTINGS
@given(vec(3), vec(3), st.floats(0.05, 2.0), st.floats(0.1, 5.0))
def test_latent_loop_error_is_symmetric_and_matches_cauchy_closed_form(zi, zj, sigma, c):
    v = gtsam.Values()
    v.insert(Z(0), zi)
    v.insert(Z(1), zj)
    f01 = jl.latent_loop_factor(Z(0), Z(1), 3, sigma=sigma, cauchy_scale=c)
    f10 = jl.latent_loop_factor(Z(1), Z(0), 3, sigma=sigma, cauchy_scale=c)
    e = np.linalg.norm(zi - zj) / sigma
    expected = 0.5 * c**2 * np.log1p((e / c) ** 2)
    assert f01.error(v) == pytest.approx(f10.error(v), rel=1e-12, abs=1e-15)
    assert f01.error(v) == pytest.approx(expected, rel=1e-9, abs=1e-15)


@SETTINGS
@given(st.integers(1, 12), st.integers(0, 10_000), st.booleans())
def test_batched_linearization_equals_gtsam_per_factor_path(n, seed, robust):
    """For random batch sizes, states and noise models the batch engine gives GTSAM's own linear system."""
    rng = np.random.default_rng(seed)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    model = jl.cauchy(3, 0.3, 0.7) if robust else jl.gaussian(3, 0.3)
    for t in range(n + 1):
        v.insert(Z(t), rng.normal(size=3))
        v.insert(X(t), nets.random_pose(rng))
        g.add(jl.CouplingFactor(DEC, X(t), Z(t), model))
        if t < n:
            g.add(jl.TransitionFactor(PRED, Z(t), Z(t + 1), rng.normal(size=2), model))
    lin = BatchLinearizer(g)
    assert lin.error(v) == pytest.approx(g.error(v), rel=1e-10)
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(g)
    H1, g1, c1 = nets.normal_equations(lin.linearize(v), ordering)
    H2, g2, c2 = nets.normal_equations(g.linearize(v), ordering)
    np.testing.assert_allclose(H1, H2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g1, g2, rtol=1e-9, atol=1e-9)
    assert c1 == pytest.approx(c2, rel=1e-10)


@SETTINGS
@given(vec(6), vec(3), st.integers(0, 5))
def test_coupling_pose_jacobian_matches_retract_differences(xi, z, k):
    pose = gtsam.Pose3.Expmap(xi)
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(Z(0), z)
    f = jl.CouplingFactor(DEC, X(0), Z(0), jl.gaussian(3, 1.0))
    (J_pose, _), _ = nets.unwhitened_jacobians(f, v)
    eps = 1e-6
    d = np.zeros(6)
    d[k] = eps
    fd = (
        f.unwhitenedError(nets.replaced(v, X(0), pose.retract(d)))
        - f.unwhitenedError(nets.replaced(v, X(0), pose.retract(-d)))
    ) / (2 * eps)
    np.testing.assert_allclose(J_pose[:, k], fd, rtol=1e-5, atol=1e-7)


@SETTINGS
@given(st.floats(1e-3, 1e3), st.floats(1e-3, 1e3))
def test_weight_sigma_round_trip(weight, base):
    s = jl.weight_to_sigma(weight, base)
    assert jl.sigma_to_weight(s, base) == pytest.approx(weight, rel=1e-12)
    # the GTSAM error of a unit residual is weight * (1/base)^2 / 2
    model = jl.gaussian(1, s)
    assert 0.5 * model.squaredMahalanobisDistance(np.ones(1)) == pytest.approx(0.5 * weight / base**2, rel=1e-9)


@SETTINGS
@given(vec(3), st.floats(0.05, 20.0), st.booleans())
def test_scaled_noise_model_scales_whitened_error(r, factor, robust):
    base = jl.cauchy(3, [0.1, 0.2, 0.3], 1.0) if robust else jl.gaussian(3, [0.1, 0.2, 0.3])
    new = scaled(base, factor)
    assert isinstance(new, gtsam.noiseModel.Robust) == robust
    g_new, g_base = (new.noise(), base.noise()) if robust else (new, base)
    np.testing.assert_allclose(g_new.whiten(r), g_base.whiten(r) / factor, rtol=1e-12, atol=1e-15)
    if robust:  # same kernel: the loss of the scaled model is the base loss at the shrunk distance
        d2 = base.squaredMahalanobisDistance(r)
        assert new.loss(new.squaredMahalanobisDistance(r)) == pytest.approx(base.loss(d2 / factor**2), rel=1e-12)
