"""Phi_pred with the world model's residual LayerNorm-MLP predictor: Jacobians against finite differences.

The traced tangent pass does not handle LayerNorm (nor the predictor's input checks and action z-scoring), so
the batched evaluation must fall back to the exact vmap(jvp) path; the result must still match differences."""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import Z
from jlaw_gtsam.factors import jacobians
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.models.predictor import ResMLPPredictor


def _predictor(seed: int, D: int, A: int) -> ResMLPPredictor:
    torch.manual_seed(seed)
    p = ResMLPPredictor(D, A, hidden=24, depth=2, action_mean=np.full(A, 0.5), action_std=np.full(A, 2.0))
    return p.double().eval()


@pytest.mark.parametrize("seed", range(3))
def test_resmlp_transition_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    D, A = 5, 4
    pred = _predictor(seed, D, A)
    a = rng.normal(size=A)
    f = jl.TransitionFactor(pred, Z(0), Z(1), a, jl.gaussian(D, 0.3))
    v = gtsam.Values()
    z0, z1 = rng.normal(size=D), rng.normal(size=D)
    v.insert(Z(0), z0)
    v.insert(Z(1), z1)
    with torch.no_grad():
        want = z1 - pred(torch.from_numpy(z0)[None], torch.from_numpy(a)[None])[0].numpy()
    np.testing.assert_allclose(f.unwhitenedError(v), want, atol=1e-12)
    (J0, J1), _ = nets.unwhitened_jacobians(f, v)
    N0 = nets.numeric_jacobian(f, v, Z(0))
    scale = max(1.0, np.abs(N0).max())
    assert np.abs(J0 - N0).max() <= 1e-6 * scale
    np.testing.assert_allclose(J1, np.eye(D), atol=1e-12)
    assert np.abs(N0 + np.eye(D)).max() > 1e-2  # the network part is not trivial


def test_resmlp_is_not_traced_and_batched_linearization_matches_one_by_one():
    rng = np.random.default_rng(5)
    D, A, T = 4, 2, 6
    pred = _predictor(1, D, A)
    before = dict(jacobians.STATS)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(T):
        values.insert(Z(t), rng.normal(size=D))
    for t in range(T - 1):
        graph.add(jl.TransitionFactor(pred, Z(t), Z(t + 1), rng.normal(size=A), jl.gaussian(D, 0.5)))
    batched = BatchLinearizer(graph).linearize(values)
    single = graph.linearize(values)
    ordering = gtsam.Ordering()
    for t in range(T):
        ordering.push_back(Z(t))
    Hb, gb, _ = nets.normal_equations(batched, ordering)
    Hs, gs, _ = nets.normal_equations(single, ordering)
    np.testing.assert_allclose(Hb, Hs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(gb, gs, rtol=1e-9, atol=1e-9)
    assert jacobians.STATS["unsupported"] > before["unsupported"]  # LayerNorm: the exact path was used
