"""Faults a user hits with messy data: unconstrained latents under masking, NaN networks, failed updates."""

import gtsam
import numpy as np
import pytest
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import Z
from jlaw_gtsam.factors.build import TermWeights, build_graph


def _masked_targets(T=8, D=3, hidden=(3, 4), seed=0):
    rng = np.random.default_rng(seed)
    targets = np.cumsum(rng.normal(0, 0.1, (T, D)), axis=0)
    observed = np.ones(T, bool)
    observed[list(hidden)] = False
    targets[~observed] = np.nan  # what a masked recording holds
    return targets, observed


def test_masked_latent_without_any_factor_is_named():
    targets, observed = _masked_targets()
    built = build_graph(steps=8, targets=targets, observed=observed)  # no predictor, no coupling
    with pytest.raises(jl.JlawError, match=r"variables z3, z4 have initial values but no factor"):
        jl.optimize(built.graph, built.initial)


def test_weak_prior_option_keeps_masked_latents_at_their_guess_and_solves():
    targets, observed = _masked_targets()
    built = build_graph(steps=8, targets=targets, observed=observed, weights=TermWeights(weak_prior_sigma=10.0))
    est, rep = jl.optimize(built.graph, built.initial, terms=built.terms)
    assert rep.terms["prior"] == pytest.approx(0.0, abs=1e-12)  # nothing pulls them away from the guess
    # the guess for a hidden latent is the last observed one (no predictor to roll forward)
    np.testing.assert_allclose(est.atVector(Z(4)), targets[2], atol=1e-9)


class _NaNAfter(torch.nn.Module):
    """A predictor that breaks (NaN) once its input leaves a range, as an unstable network does."""

    def forward(self, z, a):
        out = z + a[:, :1]
        return torch.where(z.abs().sum(-1, keepdim=True) > 5.0, torch.full_like(out, float("nan")), out)


def test_network_returning_nan_mid_solve_is_caught_before_gtsam():
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(jl.observation_factor(Z(0), np.full(2, 4.0), cauchy_scale=None))
    g.add(jl.TransitionFactor(_NaNAfter(), Z(0), Z(1), np.ones(1), jl.gaussian(2, 0.1)))
    v.insert(Z(0), np.zeros(2))
    v.insert(Z(1), np.zeros(2))
    with pytest.raises(jl.JlawError, match=r"non-finite residual .*z0, z1"):
        jl.optimize(g, v)


class _Gate(torch.nn.Module):
    """Linear predictor that returns NaN while ``broken`` is set: a network failing at one step only."""

    broken = False

    def forward(self, z, a):
        out = 0.9 * z + a[:, :1]
        return out * float("nan") if self.broken else out


def _step_graph(t, net, rng, with_obs=True):
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    v.insert(Z(t), rng.normal(size=2))
    if with_obs:
        g.add(jl.observation_factor(Z(t), rng.normal(size=2), sigma=0.5, cauchy_scale=None))
    if t > 0:
        g.add(jl.TransitionFactor(net, Z(t - 1), Z(t), np.full(1, 0.1), jl.gaussian(2, 0.2)))
    return g, v


@pytest.mark.parametrize("lag", [None, 3.0])
def test_failed_isam2_update_rolls_back_and_the_smoother_stays_usable(lag):
    net = _Gate()
    rng = np.random.default_rng(0)
    smoother = jl.IncrementalSmoother(relinearize_threshold=0.0, lag=lag)
    steps = [_step_graph(t, net, rng) for t in range(8)]
    full = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    for t, (g, v) in enumerate(steps):
        if t == 4:  # the network breaks during this step's update: rejected, state rolled back
            net.broken = True
            with pytest.raises(jl.JlawError, match="iSAM2 update failed at step 4 and was rolled back"):
                smoother.step(g, v)
            net.broken = False
        smoother.step(g, v)  # then the same step succeeds
        full.push_back(g)
        init.insert(v)
    est = smoother.finish() if lag is None else smoother.estimate()
    batch, _ = jl.optimize(full, init)
    tol = 1e-6 if lag is None else 5e-2  # fixed lag: older variables were marginalised at their estimates
    for t in range(8) if lag is None else range(5, 8):
        np.testing.assert_allclose(est.atVector(Z(t)), batch.atVector(Z(t)), atol=tol)
