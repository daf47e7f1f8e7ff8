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
