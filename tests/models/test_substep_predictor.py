"""SubstepPredictor: the raw-step predictor composed over a model step's raw actions, saved and loaded as any
predictor, linearized by the graph's traced tangent pass."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transition_checks

from jlaw_gtsam.core.errors import JlawError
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
    transition_checks.assert_jacobians_match_finite_differences(sub, D, 2 * k, rng)
    transition_checks.assert_batched_linearization_matches_one_by_one(sub, D, 2 * k, T, rng)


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


def test_residual_dropout_acts_in_training_only_and_keeps_the_state_dict(tmp_path):
    """``dropout`` drops the residual branches in train mode; in eval mode the predictor equals the same weights
    without dropout (what the factor graph linearizes), the state dict has the same keys, the rate survives a
    save and load, and the recipe's raw step takes it from ``substep_dropout``."""
    from jlaw_gtsam.training.recipe import RecipeConfig, raw_step_predictor

    torch.manual_seed(0)
    kw = dict(hidden=16, depth=2, action_mean=np.zeros(2), action_std=np.ones(2))
    plain = ResMLPPredictor(4, 2, **kw).double()
    torch.nn.init.normal_(plain.head.weight)  # a non-zero residual, so the blocks matter
    drop = ResMLPPredictor(4, 2, dropout=0.5, **kw).double()
    assert list(drop.state_dict()) == list(plain.state_dict())
    drop.load_state_dict(plain.state_dict())
    g = torch.Generator().manual_seed(1)
    z, a = torch.randn(64, 4, generator=g, dtype=torch.float64), torch.randn(64, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(drop.eval()(z, a), plain.eval()(z, a), rtol=0, atol=0)
        drop.train()
        torch.manual_seed(3)
        first, second = drop(z, a), drop(z, a)
        assert (first - second).abs().max() > 1e-3  # a fresh mask each call
        assert (first - plain(z, a)).abs().max() > 1e-3
    assert drop.config()["dropout"] == 0.5 and "dropout" not in plain.config()
    save_checkpoint(tmp_path / "d", {"predictor": drop}, frameskip=1)
    back = load_checkpoint(tmp_path / "d")["predictor"]
    assert back.config() == drop.config() and back.drop.p == 0.5
    with pytest.raises(JlawError, match="dropout must be in"):
        ResMLPPredictor(4, 2, dropout=1.0)
    acts = np.random.default_rng(0).normal(size=(50, 2)).astype(np.float32)
    cfg = RecipeConfig(predictor_substeps=True, predictor_minutes=1.0, substep_dropout=0.25).validate()
    assert raw_step_predictor(plain, acts, cfg).config()["dropout"] == 0.25
    again = raw_step_predictor(drop, acts, RecipeConfig(predictor_substeps=True, predictor_minutes=1.0).validate())
    assert "dropout" not in again.config()  # the rate is the config's, not the source predictor's
    with pytest.raises(JlawError, match="substep_dropout"):
        RecipeConfig(substep_dropout=-0.1).validate()
