"""Checks every P(z, a) predictor must pass inside Phi_pred, shared by the predictor tests.

They compare the library's linearization against independent references (finite differences through
``unwhitenedError``, GTSAM's own one-by-one ``graph.linearize``), so a new predictor kind reuses them instead of
copying the graph set-up."""

from __future__ import annotations

import gtsam
import nets
import numpy as np

import jlaw_gtsam as jl
from jlaw_gtsam import Z
from jlaw_gtsam.factors import jacobians
from jlaw_gtsam.linear.linearizer import BatchLinearizer


def assert_jacobians_match_finite_differences(pred, D: int, A: int, rng: np.random.Generator) -> None:
    """d r / d z_t against central differences, d r / d z_t+1 = I, and a network part that is not trivial."""
    f = jl.TransitionFactor(pred, Z(0), Z(1), rng.normal(size=A), jl.gaussian(D, 0.3))
    v = gtsam.Values()
    v.insert(Z(0), rng.normal(size=D))
    v.insert(Z(1), rng.normal(size=D))
    (J0, J1), _ = nets.unwhitened_jacobians(f, v)
    N0 = nets.numeric_jacobian(f, v, Z(0))
    assert np.abs(J0 - N0).max() <= 1e-6 * max(1.0, np.abs(N0).max())
    np.testing.assert_allclose(J1, np.eye(D), atol=1e-12)
    assert np.abs(N0 + np.eye(D)).max() > 1e-2


def assert_batched_linearization_matches_one_by_one(pred, D: int, A: int, T: int, rng: np.random.Generator) -> dict:
    """A chain of T - 1 transition factors: the batched linearization gives GTSAM's one-by-one normal equations,
    through the traced pass (no factor falls back to the unsupported path). Returns the Jacobian statistics from
    before, for further checks."""
    before = dict(jacobians.STATS)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(T):
        values.insert(Z(t), rng.normal(size=D))
    for t in range(T - 1):
        graph.add(jl.TransitionFactor(pred, Z(t), Z(t + 1), rng.normal(size=A), jl.gaussian(D, 0.5)))
    ordering = gtsam.Ordering()
    for t in range(T):
        ordering.push_back(Z(t))
    Hb, gb, _ = nets.normal_equations(BatchLinearizer(graph).linearize(values), ordering)
    Hs, gs, _ = nets.normal_equations(graph.linearize(values), ordering)
    np.testing.assert_allclose(Hb, Hs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(gb, gs, rtol=1e-9, atol=1e-9)
    assert jacobians.STATS["unsupported"] == before["unsupported"]  # the traced pass, not the exact path
    return before
