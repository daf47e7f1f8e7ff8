"""Phi_pred with the world model's residual LayerNorm-MLP predictor: Jacobians against finite differences.

The traced tangent pass (factors/jacobians.py) carries LayerNorm, the predictor's input checks (a torch.fx leaf)
and its action z-scoring; its Jacobians must match finite differences and torch.func.jacfwd, and the batched
linearization the one-by-one one."""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest
import torch
import transition_checks

import jlaw_gtsam as jl
from jlaw_gtsam import Z
from jlaw_gtsam.factors import jacobians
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


def test_resmlp_is_traced_and_batched_linearization_matches_one_by_one():
    rng = np.random.default_rng(5)
    D, A, T = 4, 2, 6
    pred = _predictor(1, D, A)
    before = transition_checks.assert_batched_linearization_matches_one_by_one(pred, D, A, T, rng)
    assert jacobians.STATS["traced"] > before["traced"]


@pytest.mark.parametrize("seed", range(3))
def test_traced_resmlp_jacobian_matches_jacfwd(seed):
    from jlaw_gtsam.factors.evaluation import predict_latents

    rng = np.random.default_rng(seed)
    D, A, B = 6, 3, 9
    pred = _predictor(seed, D, A)
    for blk in pred.blocks:  # LayerNorm's affine weights away from 1 / 0, so that their tangent rule is tested
        torch.nn.init.normal_(blk[0].weight, 1.0, 0.5)
        torch.nn.init.normal_(blk[0].bias, 0.0, 0.5)
    z, a = rng.normal(size=(B, D)), rng.normal(size=(B, A))
    before = dict(jacobians.STATS)
    _, J = predict_latents(pred, z, a, True)
    assert jacobians.STATS["unsupported"] == before["unsupported"]
    zt, at = torch.from_numpy(z), torch.from_numpy(a)
    want = torch.func.vmap(torch.func.jacfwd(lambda x, u: pred(x[None], u[None])[0]))(zt, at).detach().numpy()
    np.testing.assert_allclose(J, want, rtol=0, atol=1e-12)
    assert np.abs(want - np.eye(D)).max() > 1e-2
