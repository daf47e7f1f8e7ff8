"""Learned factors: analytic Jacobians against finite differences, batched vs per-factor, bad input."""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import M, X, Z
from jlaw_gtsam.factors import CouplingRecord, LatentTargetRecord, TransitionRecord, record_of
from jlaw_gtsam.linear.linearizer import BatchLinearizer

RTOL = 1e-6


def assert_jac_close(analytic, numeric, rtol=RTOL):
    scale = max(1.0, np.abs(numeric).max())
    err = np.abs(analytic - numeric).max()
    assert err <= rtol * scale, f"Jacobian mismatch: max abs err {err:.3e} (scale {scale:.3e})\n{analytic}\n{numeric}"


# ---------------------------------------------------------------------------
# TransitionFactor


@pytest.mark.parametrize("seed", range(4))
def test_transition_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    D, A_DIM = 4, 3
    pred = nets.MLPPredictor(D, A_DIM, hidden=12, seed=seed)
    a = rng.normal(size=A_DIM)
    sigma = 0.37
    f = jl.TransitionFactor(pred, Z(3), Z(4), a, jl.gaussian(D, sigma))
    v = gtsam.Values()
    z0, z1 = rng.normal(scale=1.5, size=D), rng.normal(scale=1.5, size=D)
    v.insert(Z(3), z0)
    v.insert(Z(4), z1)

    # residual convention z_{t+1} - P(z_t, a_t), against the network evaluated directly
    np.testing.assert_allclose(f.unwhitenedError(v), z1 - pred.numpy_forward(z0, a), rtol=0, atol=1e-12)

    (J0, J1), r = nets.unwhitened_jacobians(f, v)
    np.testing.assert_allclose(r, z1 - pred.numpy_forward(z0, a), atol=1e-12)
    N0 = nets.numeric_jacobian(f, v, Z(3))
    N1 = nets.numeric_jacobian(f, v, Z(4))
    assert_jac_close(J0, N0)
    assert_jac_close(J1, N1)
    np.testing.assert_allclose(J1, np.eye(D), atol=1e-12)
    # the MLP part is not trivial: dP/dz is far from the identity
    assert np.abs(N0 + np.eye(D)).max() > 1e-2


def test_transition_jacobian_with_linear_predictor_is_exact():
    rng = np.random.default_rng(7)
    D, A_DIM = 3, 2
    Am, Bm = rng.normal(size=(D, D)), rng.normal(size=(D, A_DIM))
    f = jl.TransitionFactor(
        nets.LinearPredictor(Am, Bm), Z(0), Z(1), rng.normal(size=A_DIM), jl.gaussian(D, np.array([0.1, 0.2, 0.3]))
    )
    v = gtsam.Values()
    v.insert(Z(0), rng.normal(size=D))
    v.insert(Z(1), rng.normal(size=D))
    (J0, J1), _ = nets.unwhitened_jacobians(f, v)
    np.testing.assert_allclose(J0, -Am, atol=1e-12)
    np.testing.assert_allclose(J1, np.eye(D), atol=1e-12)


# ---------------------------------------------------------------------------
# CouplingFactor


@pytest.mark.parametrize("seed", range(5))
def test_coupling_jacobians_match_gtsam_retract(seed):
    rng = np.random.default_rng(100 + seed)
    D = 5
    dec = nets.PoseMLPDecoder(D, hidden=10, seed=seed)
    pose = nets.random_pose(rng, rot=1.2, trans=2.0)
    z = rng.normal(size=D)
    sigma = 0.21
    f = jl.CouplingFactor(dec, X(0), Z(0), jl.gaussian(D, sigma))
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(Z(0), z)

    np.testing.assert_allclose(f.unwhitenedError(v), z - dec.numpy_forward(pose), atol=1e-12)
    (Jx, Jz), r = nets.unwhitened_jacobians(f, v)
    assert Jx.shape == (D, 6) and Jz.shape == (D, D)
    np.testing.assert_allclose(r, z - dec.numpy_forward(pose), atol=1e-12)
    Nx = nets.numeric_jacobian(f, v, X(0))
    assert_jac_close(Jx, Nx)
    # every tangent direction matters (rotation and translation): a transposed or
    # left-multiplied convention would not pass the comparison above
    assert np.abs(Nx[:, :3]).max() > 1e-2 and np.abs(Nx[:, 3:]).max() > 1e-2
    assert_jac_close(Jz, nets.numeric_jacobian(f, v, Z(0)))


@pytest.mark.parametrize("seed", range(3))
def test_coupling_with_target_has_pose_key_only(seed):
    rng = np.random.default_rng(200 + seed)
    D = 4
    dec = nets.PoseMLPDecoder(D, seed=10 + seed)
    pose = nets.random_pose(rng)
    target = rng.normal(size=D)
    f = jl.CouplingFactor(dec, X(2), None, jl.gaussian(D, 0.5), target=target)
    assert list(f.keys()) == [X(2)]
    v = gtsam.Values()
    v.insert(X(2), pose)
    np.testing.assert_allclose(f.unwhitenedError(v), target - dec.numpy_forward(pose), atol=1e-12)
    (Jx,), _ = nets.unwhitened_jacobians(f, v)
    assert_jac_close(Jx, nets.numeric_jacobian(f, v, X(2)))


def test_coupling_needs_exactly_one_of_key_and_target():
    dec = nets.PoseMLPDecoder(3)
    with pytest.raises(jl.JlawError, match="exactly one of key_z and target"):
        jl.CouplingFactor(dec, X(0), Z(0), jl.gaussian(3, 1.0), target=np.zeros(3))
    with pytest.raises(jl.JlawError, match="exactly one of key_z and target"):
        jl.CouplingFactor(dec, X(0), None, jl.gaussian(3, 1.0))
    with pytest.raises(jl.JlawError, match="target has length 2, expected 3"):
        jl.CouplingFactor(dec, X(0), None, jl.gaussian(3, 1.0), target=np.zeros(2))


# ---------------------------------------------------------------------------
# Proprioceptive coupling


def test_proprio_coupling_residual_is_z_minus_decoded_measurement():
    rng = np.random.default_rng(3)
    T, S, D = 5, 3, 4
    dec = nets.MLPDecoder(S, D, seed=4)
    meas = rng.normal(size=(T, S))
    zs = rng.normal(size=(T, D))
    with torch.no_grad():
        h = dec(torch.as_tensor(meas)).numpy()
    v = gtsam.Values()
    for t in range(T):
        v.insert(Z(t), zs[t])
    batch = jl.proprio_coupling_factors(dec, [Z(t) for t in range(T)], meas, jl.gaussian(D, 0.3))
    assert len(batch) == T
    for t, f in enumerate(batch):
        assert list(f.keys()) == [Z(t)]
        np.testing.assert_allclose(f.unwhitenedError(v), zs[t] - h[t], atol=1e-12)
        single = jl.ProprioCouplingFactor(dec, Z(t), meas[t], jl.gaussian(D, 0.3))
        np.testing.assert_allclose(single.unwhitenedError(v), zs[t] - h[t], atol=1e-12)
        # Jacobian w.r.t. z is the identity (s is data, not a variable)
        (Jz,), _ = nets.unwhitened_jacobians(single, v)
        np.testing.assert_allclose(Jz, np.eye(D), atol=1e-12)
        # error = 0.5 ||r / sigma||^2
        assert single.error(v) == pytest.approx(0.5 * np.sum(((zs[t] - h[t]) / 0.3) ** 2), rel=1e-12)


def test_proprio_coupling_factors_bad_measurements():
    dec = nets.MLPDecoder(2, 3)
    with pytest.raises(jl.JlawError, match=r"measurements must have shape \(3, S\)"):
        jl.proprio_coupling_factors(dec, [Z(0), Z(1), Z(2)], np.zeros((2, 2)), jl.gaussian(3, 1.0))
    bad = np.zeros((3, 2))
    bad[1, 0] = np.nan
    with pytest.raises(jl.JlawError, match=r"NaN or Inf at rows \[1\]"):
        jl.proprio_coupling_factors(dec, [Z(0), Z(1), Z(2)], bad, jl.gaussian(3, 1.0))


# ---------------------------------------------------------------------------
# Batched linearization equals GTSAM's per-factor linearization


@pytest.mark.parametrize("seed,robust_learned", [(0, True), (1, True), (2, False)])
def test_batched_linearization_equals_per_factor(seed, robust_learned):
    graph, values, _ = nets.mixed_graph(seed=seed, robust_learned=robust_learned)
    bl = BatchLinearizer(graph)
    assert bl.num_learned == 5 + 6 + 2 + 6  # transitions, couplings, target couplings, proprio
    # the graph is far from any optimum: some robust weights are well below one
    n_downweighted = 0
    for i in range(graph.size()):
        f = graph.at(i)
        m = f.noiseModel() if hasattr(f, "noiseModel") else None
        if isinstance(m, gtsam.noiseModel.Robust):
            w = m.robust().weight(float(np.linalg.norm(m.noise().whiten(f.unwhitenedError(values)))))
            n_downweighted += w < 0.5
    assert n_downweighted >= 3

    ref = graph.linearize(values)
    mine = bl.linearize(values)
    assert mine.size() == ref.size()
    ordering = gtsam.Ordering()
    for k in sorted(values.keys()):
        ordering.push_back(k)
    H_ref, g_ref, c_ref = nets.normal_equations(ref, ordering)
    H, g, c = nets.normal_equations(mine, ordering)
    scale = np.abs(H_ref).max()
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(g_ref).max()))
    assert c == pytest.approx(c_ref, rel=1e-10)

    assert bl.error(values) == pytest.approx(graph.error(values), rel=1e-12)
    # the per-term split adds up to the same objective
    assert sum(bl.term_errors(values).values()) == pytest.approx(graph.error(values), rel=1e-12)


def test_batched_error_matches_learned_factor_errors_one_by_one():
    graph, values, _ = nets.mixed_graph(seed=5)
    bl = BatchLinearizer(graph)
    per_factor = sum(graph.at(i).error(values) for i in range(graph.size()))
    assert bl.error(values) == pytest.approx(per_factor, rel=1e-12)
    terms = bl.term_errors(values)
    learned = {"pred": 0.0, "couple": 0.0}
    for i in range(graph.size()):
        # graph.at() hands back a plain gtsam.CustomFactor, so ask for the record behind it
        f = graph.at(i)
        rec = record_of(f)
        if isinstance(rec, TransitionRecord):
            learned["pred"] += f.error(values)
        elif isinstance(rec, (CouplingRecord, LatentTargetRecord)):
            learned["couple"] += f.error(values)
    assert learned["pred"] > 0 and learned["couple"] > 0
    assert terms["pred"] == pytest.approx(learned["pred"], rel=1e-12)
    assert terms["couple"] == pytest.approx(learned["couple"], rel=1e-12)


# ---------------------------------------------------------------------------
# Bad input: a JlawError with a message that says what is wrong, never a crash


def _two_latents(D=3):
    v = gtsam.Values()
    v.insert(Z(0), np.full(D, 0.5))
    v.insert(Z(1), np.full(D, -0.5))
    return v


def test_predictor_wrong_shape_raises():
    f = jl.TransitionFactor(nets.WrongShapePredictor(3, 2), Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.1))
    v = _two_latents()
    with pytest.raises(jl.JlawError, match=r"returned shape \(1, 4\), expected \(1, 3\)"):
        f.unwhitenedError(v)
    with pytest.raises(jl.JlawError, match=r"returned shape \(1, 4\), expected \(1, 3\)"):
        f.linearize(v)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    with pytest.raises(jl.JlawError, match="returned shape"):
        g.error(v)  # through GTSAM's C++ and back
    with pytest.raises(jl.JlawError, match="returned shape"):
        jl.optimize(g, v)  # through the batched path


def test_predictor_nan_output_raises():
    f = jl.TransitionFactor(nets.NaNPredictor(), Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.1))
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    v = _two_latents()
    with pytest.raises(jl.JlawError, match=r"non-finite residual .* TransitionRecord\(z0, z1\)"):
        f.unwhitenedError(v)
    with pytest.raises(jl.JlawError, match="non-finite residual"):
        BatchLinearizer(g).error(v)
    with pytest.raises(jl.JlawError, match="non-finite"):
        jl.optimize(g, v)


def test_predictor_nan_jacobian_raises():
    f = jl.TransitionFactor(nets.NaNJacobianPredictor(), Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.1))
    v = gtsam.Values()
    v.insert(Z(0), np.zeros(3))
    v.insert(Z(1), np.zeros(3))
    assert np.all(np.isfinite(f.unwhitenedError(v)))  # the value itself is fine
    with pytest.raises(jl.JlawError, match="non-finite Jacobian"):
        f.linearize(v)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    with pytest.raises(jl.JlawError, match="non-finite Jacobian"):
        BatchLinearizer(g).linearize(v)


def test_action_with_nan_raises():
    with pytest.raises(jl.JlawError, match="action contains NaN"):
        jl.TransitionFactor(nets.MLPPredictor(3, 2), Z(0), Z(1), np.array([0.0, np.nan]), jl.gaussian(3, 0.1))


def test_noise_dimension_differs_from_latent_dimension():
    f = jl.TransitionFactor(nets.MLPPredictor(4, 2), Z(0), Z(1), np.ones(2), jl.gaussian(4, 0.1))
    v = _two_latents(D=3)
    with pytest.raises(jl.JlawError, match="variable z0 has dimension 3, expected 4"):
        f.unwhitenedError(v)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    with pytest.raises(jl.JlawError, match="has dimension 3, expected 4"):
        jl.optimize(g, v)
    # a native factor builder checks an explicit noise model's dimension up front
    with pytest.raises(jl.JlawError, match="noise model has dimension 4, expected 3"):
        jl.observation_factor(Z(0), np.zeros(3), noise_model=jl.gaussian(4, 1.0))


def test_wrong_variable_type_raises():
    dec = nets.PoseMLPDecoder(3)
    f = jl.CouplingFactor(dec, X(0), Z(0), jl.gaussian(3, 0.1))
    v = gtsam.Values()
    v.insert(X(0), np.zeros(6))  # a vector where a pose belongs
    v.insert(Z(0), np.zeros(3))
    with pytest.raises(jl.JlawError, match="variable x0 is not a gtsam.Pose3"):
        f.unwhitenedError(v)
    v2 = gtsam.Values()
    v2.insert(X(0), gtsam.Pose3())
    v2.insert(Z(0), gtsam.Pose3())  # a pose where a vector belongs
    with pytest.raises(jl.JlawError, match="variable z0 is not a vector"):
        f.unwhitenedError(v2)


def test_missing_key_in_graph_error_propagates_through_gtsam():
    f = jl.TransitionFactor(nets.MLPPredictor(3, 2), Z(0), Z(5), np.ones(2), jl.gaussian(3, 0.1))
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    v = _two_latents()
    # the callback's JlawError comes back through GTSAM's C++ unchanged (no segfault, no RuntimeError)
    with pytest.raises(jl.JlawError, match="no value for variable z5"):
        g.error(v)
    with pytest.raises(jl.JlawError, match="no value for variable z5"):
        g.linearize(v)


def test_missing_key_in_graph_error_gtsam_optimizer():
    f = jl.TransitionFactor(nets.MLPPredictor(3, 2), Z(0), Z(5), np.ones(2), jl.gaussian(3, 0.1))
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    # GTSAM's own optimizer calls the callback without checking keys first: the JlawError arrives intact
    with pytest.raises(jl.JlawError, match="no value for variable z5"):
        gtsam.LevenbergMarquardtOptimizer(g, _two_latents(), gtsam.LevenbergMarquardtParams()).optimize()


def test_optimize_names_missing_key():
    g = gtsam.NonlinearFactorGraph()
    g.add(jl.TransitionFactor(nets.MLPPredictor(3, 2), Z(0), Z(5), np.ones(2), jl.gaussian(3, 0.1)))
    g.add(jl.observation_factor(Z(0), np.zeros(3)))
    with pytest.raises(jl.JlawError, match=r"no initial value: z5$"):
        jl.optimize(g, _two_latents())
    # a native factor's missing key is named too
    g2 = gtsam.NonlinearFactorGraph()
    g2.add(jl.landmark_factor(Z(0), M(7), 3))
    with pytest.raises(jl.JlawError, match="m7"):
        jl.optimize(g2, _two_latents())


def test_optimize_rejects_non_values_initial():
    g = gtsam.NonlinearFactorGraph()
    g.add(jl.observation_factor(Z(0), np.zeros(3)))
    with pytest.raises(jl.JlawError, match="initial must be a gtsam.Values, got dict"):
        jl.optimize(g, {Z(0): np.zeros(3)})
    with pytest.raises(jl.JlawError, match="expected a gtsam.NonlinearFactorGraph, got list"):
        jl.optimize([], _two_latents())


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan"), float("inf")])
def test_gaussian_rejects_bad_sigma(sigma):
    with pytest.raises(jl.JlawError, match="sigma must be positive and finite"):
        jl.gaussian(3, sigma)


def test_gaussian_rejects_bad_sigma_vector():
    with pytest.raises(jl.JlawError, match="every sigma must be positive"):
        jl.gaussian(3, [1.0, 0.0, 2.0])
    with pytest.raises(jl.JlawError, match=r"sigmas have shape \(2,\), expected \(3,\)"):
        jl.gaussian(3, [1.0, 2.0])
    with pytest.raises(jl.JlawError, match="noise dimension must be positive"):
        jl.gaussian(0, 1.0)
    with pytest.raises(jl.JlawError, match="Cauchy scale must be positive"):
        jl.cauchy(3, 1.0, 0.0)


def test_bad_keys_and_modules_raise():
    with pytest.raises(jl.JlawError, match="key_z must be an integer gtsam key"):
        jl.TransitionFactor(nets.MLPPredictor(3, 2), "z0", Z(1), np.ones(2), jl.gaussian(3, 0.1))
    with pytest.raises(jl.JlawError, match="noise_model must be a gtsam.noiseModel"):
        jl.TransitionFactor(nets.MLPPredictor(3, 2), Z(0), Z(1), np.ones(2), 0.1)
    with pytest.raises(jl.JlawError, match="predictor must be a torch.nn.Module"):
        jl.TransitionFactor(42, Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.1))


# ---------------------------------------------------------------------------
# Plain callables and failures inside a network


def test_plain_callable_predictor_is_usable():
    f = jl.TransitionFactor(lambda z, a: 0.5 * z, Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.1))
    v = _two_latents()
    np.testing.assert_allclose(f.unwhitenedError(v), np.full(3, -0.75), atol=1e-12)


def test_action_of_wrong_length_for_network_raises_jlaw_error():
    f = jl.TransitionFactor(nets.MLPPredictor(3, 2), Z(0), Z(1), np.ones(3), jl.gaussian(3, 0.1))
    with pytest.raises(jl.JlawError, match="z0"):
        f.unwhitenedError(_two_latents())
