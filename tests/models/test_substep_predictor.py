"""SubstepPredictor: the raw-step predictor composed over a model step's raw actions, saved and loaded as any
predictor, linearized by the graph's traced tangent pass."""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import Z
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.factors import jacobians
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.predictor import EnsemblePredictor, ResMLPPredictor, SubstepPredictor, build_predictor


def _step(D=4, A=2, seed=0):
    torch.manual_seed(seed)
    p = ResMLPPredictor(D, A, hidden=12, depth=2, action_mean=np.full(A, 0.5), action_std=np.full(A, 2.0))
    return p.double().eval()


def test_substeps_compose_the_step_over_the_raw_actions_in_order(tmp_path):
    step = _step()
    sub = SubstepPredictor(step, 3).double().eval()
    assert sub.action_dim == 6 and sub.latent_dim == 4
    g = torch.Generator().manual_seed(2)
    z, a = torch.randn(5, 4, generator=g, dtype=torch.float64), torch.randn(5, 6, generator=g, dtype=torch.float64)
    with torch.no_grad():
        want = step(step(step(z, a[:, 0:2]), a[:, 2:4]), a[:, 4:6])
        got = sub(z, a)
        reversed_order = step(step(step(z, a[:, 4:6]), a[:, 2:4]), a[:, 0:2])
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert (got - reversed_order).abs().max() > 1e-3  # the order of the raw actions matters
    save_checkpoint(tmp_path / "sub", {"predictor": sub}, frameskip=3)
    back = load_checkpoint(tmp_path / "sub")["predictor"].double().eval()
    assert isinstance(back, SubstepPredictor) and back.substeps == 3
    with torch.no_grad():
        torch.testing.assert_close(back(z, a), got, rtol=0, atol=0)
    assert isinstance(build_predictor(sub.config()).step, ResMLPPredictor)
    ens = EnsemblePredictor([sub, SubstepPredictor(_step(seed=1), 3)]).double().eval()  # substeps can be members
    with torch.no_grad():
        assert ens(z, a).shape == (5, 4)


def test_substep_transition_jacobians_match_finite_differences_and_are_traced():
    rng = np.random.default_rng(4)
    D, k, T = 4, 3, 5
    sub = SubstepPredictor(_step(D), k).double().eval()
    f = jl.TransitionFactor(sub, Z(0), Z(1), rng.normal(size=2 * k), jl.gaussian(D, 0.3))
    v = gtsam.Values()
    v.insert(Z(0), rng.normal(size=D))
    v.insert(Z(1), rng.normal(size=D))
    (J0, J1), _ = nets.unwhitened_jacobians(f, v)
    N0 = nets.numeric_jacobian(f, v, Z(0))
    assert np.abs(J0 - N0).max() <= 1e-6 * max(1.0, np.abs(N0).max())
    np.testing.assert_allclose(J1, np.eye(D), atol=1e-12)
    assert np.abs(N0 + np.eye(D)).max() > 1e-2
    before = dict(jacobians.STATS)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(T):
        values.insert(Z(t), rng.normal(size=D))
    for t in range(T - 1):
        graph.add(jl.TransitionFactor(sub, Z(t), Z(t + 1), rng.normal(size=2 * k), jl.gaussian(D, 0.5)))
    ordering = gtsam.Ordering()
    for t in range(T):
        ordering.push_back(Z(t))
    Hb, gb, _ = nets.normal_equations(BatchLinearizer(graph).linearize(values), ordering)
    Hs, gs, _ = nets.normal_equations(graph.linearize(values), ordering)
    np.testing.assert_allclose(Hb, Hs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(gb, gs, rtol=1e-9, atol=1e-9)
    assert jacobians.STATS["unsupported"] == before["unsupported"]


@pytest.mark.parametrize("substeps, match", [(0, "positive integer"), (2.5, "positive integer"), (True, "integer")])
def test_bad_substeps_are_refused(substeps, match):
    with pytest.raises(JlawError, match=match):
        SubstepPredictor(_step(), substeps)


def test_a_wrong_action_width_is_refused():
    sub = SubstepPredictor(_step(), 3)
    with pytest.raises(JlawError, match="expected 6"):
        sub(torch.zeros(2, 4), torch.zeros(2, 4))
    with pytest.raises(JlawError, match="not a predictor"):
        SubstepPredictor(torch.nn.Linear(2, 2), 2)
