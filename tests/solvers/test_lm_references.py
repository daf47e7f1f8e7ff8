"""Checks found missing by planting bugs (issue 13): each fails when its bug is planted, against an independent
reference (GTSAM's own Levenberg-Marquardt, a dense numpy IRLS), through the public ``jlaw_gtsam`` names.

- an LM that accepts every step                 -> test_lm_rejects_bad_steps_like_gtsam
- a Cauchy weight applied twice in ``optimize`` -> test_optimize_with_robust_factors_matches_dense_irls[gtsam|chain]
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import Z


def cauchy_loss(e, c):
    """GTSAM's Cauchy loss of a whitened residual norm e: c^2/2 log(1 + e^2/c^2)."""
    return 0.5 * c * c * np.log1p((e / c) ** 2)


def cauchy_weight(e, c):
    return 1.0 / (1.0 + (e / c) ** 2)


# ============================================================== 3. LM step acceptance and lambda updates


class SinPredictor(torch.nn.Module):
    """z' = 2 sin(z) + a: nonlinear enough that Gauss-Newton steps overshoot and LM must reject some."""

    def forward(self, z, a):
        return 2.0 * torch.sin(z) + a


def _sin_chain(seed=0, T=4, sigma=0.05):
    rng = np.random.default_rng(seed)
    net = SinPredictor()
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(jl.observation_factor(Z(0), np.array([rng.normal()]), 1.0, cauchy_scale=None))
    for t in range(T - 1):
        g.add(jl.TransitionFactor(net, Z(t), Z(t + 1), np.array([rng.normal()]), jl.gaussian(1, sigma)))
    g.add(jl.observation_factor(Z(T - 1), np.array([2 * rng.normal()]), 0.1, cauchy_scale=None))
    for t in range(T):
        v.insert(Z(t), np.array([rng.normal()]))
    return g, v


def _gtsam_lm(graph, initial):
    """GTSAM's own LM one iteration at a time: errors, lambdas, final values."""
    p = gtsam.LevenbergMarquardtParams()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, p)
    errors, lambdas = [opt.error()], [opt.lambda_()]
    for _ in range(p.getMaxIterations()):
        opt.iterate()
        errors.append(opt.error())
        lambdas.append(opt.lambda_())
        if gtsam.checkConvergence(p, errors[-2], errors[-1]):
            break
    return errors, lambdas, opt.values()


def test_lm_rejects_bad_steps_like_gtsam():
    graph, initial = _sin_chain()
    ref_err, ref_lam, ref_values = _gtsam_lm(graph, initial)
    # the problem really needs step rejection: GTSAM raised lambda in some iterations
    assert sum(b >= a for a, b in zip(ref_lam, ref_lam[1:])) >= 2
    lams = []
    est, rep = jl.optimize(graph, initial, jl.LMParams(), progress=lambda it, err, lam: lams.append(lam))
    h = np.asarray(rep.history)
    assert np.all(np.diff(h) <= 1e-12 * h[:-1]), f"LM accepted a step that raised the error: {h.tolist()}"
    np.testing.assert_allclose(h, ref_err[: len(h)], rtol=1e-6)
    assert len(h) == len(ref_err)
    np.testing.assert_allclose(lams, ref_lam[1 : len(lams) + 1], rtol=1e-9)  # the lambda updates too
    assert rep.final_error == pytest.approx(ref_err[-1], rel=1e-6)
    for t in range(4):
        np.testing.assert_allclose(est.atVector(Z(t)), ref_values.atVector(Z(t)), atol=1e-6)


# ============================================================== 4. robust factors in optimize vs dense IRLS


class LinearPredictor(torch.nn.Module):
    def __init__(self, A, B):
        super().__init__()
        self.A = torch.nn.Parameter(torch.as_tensor(A, dtype=torch.float64), requires_grad=False)
        self.B = torch.nn.Parameter(torch.as_tensor(B, dtype=torch.float64), requires_grad=False)

    def forward(self, z, a):
        return z @ self.A.T + a @ self.B.T


def _robust_linear_problem(seed=0, T=8, D=2):
    """Cauchy observations (native factors) and Cauchy transitions (learned factors) of a linear model, with
    outliers; and the same problem as dense blocks (rows of each factor, its sigma, its Cauchy scale)."""
    rng = np.random.default_rng(seed)
    A = np.eye(D) + 0.2 * rng.normal(size=(D, D))
    B = rng.normal(size=(D, D))
    net = LinearPredictor(A, B)
    n = T * D
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    dense = []  # (J (D, n), y (D,), sigma, cauchy) : residual J x - y
    obs_sigma, obs_c, tr_sigma, tr_c = 0.3, 1.0, 0.2, 0.8
    truth = [rng.normal(size=D)]
    acts = rng.normal(size=(T - 1, D))
    for t in range(T - 1):
        truth.append(A @ truth[-1] + B @ acts[t])
    for t in range(T):
        y = truth[t] + rng.normal(0, 0.05, D) + (np.array([4.0, -3.0]) if t in (2, 6) else 0.0)  # two outliers
        g.add(jl.observation_factor(Z(t), y, obs_sigma, cauchy_scale=obs_c))
        J = np.zeros((D, n))
        J[:, t * D : (t + 1) * D] = np.eye(D)
        dense.append((J, y, obs_sigma, obs_c))
        v.insert(Z(t), y + rng.normal(0, 0.3, D))
    for t in range(T - 1):
        a = acts[t] + (np.array([3.0, 0.0]) if t == 4 else 0.0)  # one wrong action: an outlier transition
        g.add(jl.TransitionFactor(net, Z(t), Z(t + 1), a, jl.cauchy(D, tr_sigma, tr_c)))
        J = np.zeros((D, n))
        J[:, (t + 1) * D : (t + 2) * D] = np.eye(D)
        J[:, t * D : (t + 1) * D] = -A
        dense.append((J, B @ a, tr_sigma, tr_c))
    return g, v, dense, T, D


def _dense_irls(dense, x0, iterations=500):
    """Iteratively reweighted least squares with GTSAM's Cauchy weights, by numpy lstsq."""
    x = x0.copy()
    for _ in range(iterations):
        rows, rhs = [], []
        for J, y, s, c in dense:
            e = np.linalg.norm((J @ x - y) / s)
            sw = np.sqrt(cauchy_weight(e, c)) / s
            rows.append(J * sw)
            rhs.append(y * sw)
        new = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        if np.max(np.abs(new - x)) < 1e-13:
            return new
        x = new
    return x


def _robust_cost(dense, x):
    return sum(cauchy_loss(np.linalg.norm((J @ x - y) / s), c) for J, y, s, c in dense)


@pytest.mark.parametrize("solver", ["gtsam", "chain"])
def test_optimize_with_robust_factors_matches_dense_irls(solver):
    g, v, dense, T, D = _robust_linear_problem()
    x0 = np.concatenate([v.atVector(Z(t)) for t in range(T)])
    ref = _dense_irls(dense, x0)
    est, rep = jl.optimize(
        g, v, jl.LMParams(max_iterations=200, relative_tolerance=1e-12, absolute_tolerance=1e-14, linear_solver=solver)
    )
    x = np.concatenate([est.atVector(Z(t)) for t in range(T)])
    # the objective the solver reports is the robust cost (closed form), and its optimum is IRLS's fixed point
    assert rep.final_error == pytest.approx(_robust_cost(dense, x), rel=1e-9)
    np.testing.assert_allclose(x, ref, atol=1e-6)
    assert _robust_cost(dense, x) <= _robust_cost(dense, ref) * (1 + 1e-9)
