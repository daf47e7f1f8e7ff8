"""Robust terms as the paper writes them: lambda outside the Cauchy kernel, c on the raw latent residual.

The derivation is in docs/equations.md ("Robust terms: where λ and c sit"). These tests check the GTSAM
objective and its gradient (``-A^T b`` of the linearization, what LM and L-BFGS use) against the formula
written out by hand, for every kernel form, and against finite differences.
"""

import gtsam
import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam import Z
from jlaw_gtsam.factors.build import TermWeights, build_graph
from jlaw_gtsam.factors.latent import latent_loop_factor, observation_factor
from jlaw_gtsam.factors.noise import DEFAULT_CAUCHY, KERNELS, kernel_scale, robust_term


def paper_objective(kernel, r, lam, c, base):
    """The loop/observation term of weight lam on residual r, in GTSAM's units (the observation term is
    0.5 ||r / base||^2), written from the paper's formula, not from the code."""
    n2 = float(r @ r)
    if kernel == "paper":  # lam * rho_c(||r||^2), rho_c(s) = c^2/2 log(1 + s/c^2), over base^2 (obs units)
        return lam / base**2 * 0.5 * c**2 * np.log1p(n2 / c**2)
    if kernel == "outside":  # lam * rho_c(||r/base||^2)
        return lam * 0.5 * c**2 * np.log1p(n2 / base**2 / c**2)
    return 0.5 * c**2 * np.log1p(lam * n2 / base**2 / c**2)  # inside: rho_c(lam ||r/base||^2)


def paper_gradient(kernel, r, lam, c, base):
    """d/dr of `paper_objective`."""
    n2 = float(r @ r)
    if kernel == "paper":
        return lam / base**2 * r / (1 + n2 / c**2)
    if kernel == "outside":
        return lam / base**2 * r / (1 + n2 / (base * c) ** 2)
    return lam / base**2 * r / (1 + lam * n2 / (base * c) ** 2)


def _loop_graph(kernel, zi, zj, lam, c, base):
    w = TermWeights(obs_sigma=base, loop_sigma=jl.weight_to_sigma(lam, base), loop_cauchy=c, kernel=kernel)
    built = build_graph(steps=2, initial_latents=np.stack([zi, zj]), latent_loops=[(0, 1)], weights=w)
    return built.graph, built.initial


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("seed", range(4))
def test_loop_term_objective_and_gradient_match_the_hand_written_formula(kernel, seed):
    rng = np.random.default_rng(seed)
    D = 5
    zi, zj = rng.normal(size=D), rng.normal(size=D) * rng.uniform(0.05, 3)
    lam, c, base = rng.uniform(0.1, 30), rng.uniform(0.1, 2), rng.uniform(0.01, 0.5)
    g, v = _loop_graph(kernel, zi, zj, lam, c, base)
    r = zj - zi
    assert g.error(v) == pytest.approx(paper_objective(kernel, r, lam, c, base), rel=1e-10)
    # gradient: the linearization's -A^T b (GTSAM's robust reweighting included) equals d/dz of the formula
    grad = g.linearize(v).gradientAtZero()
    gj = paper_gradient(kernel, r, lam, c, base)
    np.testing.assert_allclose(grad.at(Z(1)), gj, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(gj).max()))
    np.testing.assert_allclose(grad.at(Z(0)), -gj, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(gj).max()))
    # and finite differences of the objective agree with both
    eps = 1e-6 * max(1.0, float(np.linalg.norm(r)))
    for k in range(D):
        d = np.zeros(D)
        d[k] = eps
        fp = paper_objective(kernel, r + d, lam, c, base)
        fm = paper_objective(kernel, r - d, lam, c, base)
        assert (fp - fm) / (2 * eps) == pytest.approx(gj[k], rel=1e-5, abs=1e-7 * max(1.0, abs(gj).max()))


def test_paper_kernel_is_independent_of_the_observation_sigma_in_raw_units():
    """In the paper's form the kernel switches at ||r|| = c whatever sigma is: the weight of a residual of
    raw norm c is half that of a tiny one (GTSAM's weight w(e) = 1 / (1 + e^2/k^2))."""
    for base in (0.005, 0.1, 2.0):
        for lam in (0.1, 20.0):
            sigma = jl.weight_to_sigma(lam, base)
            k = kernel_scale(sigma, 0.5, "paper", base)
            e = 0.5 / sigma  # whitened norm of a raw residual of norm c = 0.5
            assert 1 / (1 + e**2 / k**2) == pytest.approx(0.5)


def test_inside_form_is_gtsams_cauchy_and_the_earlier_default():
    m = robust_term(3, 0.2, 1.5, "inside")
    assert isinstance(m, gtsam.noiseModel.Robust)
    r = np.array([0.3, -0.1, 0.7])
    e2 = float(r @ r) / 0.04
    assert m.loss(m.squaredMahalanobisDistance(r)) == pytest.approx(0.5 * 1.5**2 * np.log1p(e2 / 1.5**2))
    # the factor-level helpers keep GTSAM's convention unless told otherwise
    v = gtsam.Values()
    v.insert(Z(0), np.zeros(3))
    v.insert(Z(1), r)
    f = latent_loop_factor(Z(0), Z(1), 3, sigma=0.2, cauchy_scale=1.5)
    assert f.error(v) == pytest.approx(0.5 * 1.5**2 * np.log1p(e2 / 1.5**2))
    fp = latent_loop_factor(Z(0), Z(1), 3, sigma=0.2, cauchy_scale=1.5, kernel="paper", base_sigma=0.2)
    assert fp.error(v) == pytest.approx(paper_objective("paper", r, 1.0, 1.5, 0.2))


def test_robust_observation_term_in_the_paper_form():
    rng = np.random.default_rng(3)
    tg = rng.normal(size=(3, 4))
    z0 = tg + rng.normal(size=tg.shape) * np.array([[0.1], [2.0], [0.01]])
    for kernel in KERNELS:
        w = TermWeights(obs_sigma=0.05, obs_cauchy=0.7, kernel=kernel)
        built = build_graph(steps=3, targets=tg, initial_latents=z0, weights=w)
        want = sum(paper_objective(kernel, z0[t] - tg[t], 1.0, 0.7, 0.05) for t in range(3))
        assert built.graph.error(built.initial) == pytest.approx(want, rel=1e-10)
    f = observation_factor(Z(0), tg[0], sigma=0.05, cauchy_scale=0.7, kernel="paper")
    v = gtsam.Values()
    v.insert(Z(0), z0[0])
    assert f.error(v) == pytest.approx(paper_objective("paper", z0[0] - tg[0], 1.0, 0.7, 0.05))


def test_one_default_cauchy_scale_and_the_paper_form_by_default():
    w = TermWeights()
    assert w.obs_cauchy == w.loop_cauchy == DEFAULT_CAUCHY == 1.0
    assert w.kernel == "paper"
    assert TermWeights.from_weights(0.1, 0.2, obs_cauchy=DEFAULT_CAUCHY).obs_cauchy == DEFAULT_CAUCHY
    with pytest.raises(jl.JlawError, match="kernel must be one of"):
        TermWeights(kernel="whitened")
    with pytest.raises(jl.JlawError, match="scalar sigma"):
        robust_term(3, [0.1, 0.2, 0.3], 1.0, "paper")
