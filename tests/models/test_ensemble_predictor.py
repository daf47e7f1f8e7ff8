"""EnsemblePredictor: the weighted mean of its members, saved and loaded as any predictor, linearized by the
graph's traced tangent pass; the ensemble script keeps the base checkpoint and refuses a member on another
encoder."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import transition_checks
from clitools import experiment_script

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.predictor import EnsemblePredictor, MLPPredictor, ResMLPPredictor, build_predictor
from jlaw_gtsam.models.world_model import build_world_model

TINY_CNN = dict(kind="cnn", image_size=32, latent_dim=8, channels=[4, 8], projector_hidden=16)


def _members(D=5, A=3, seed=0):
    torch.manual_seed(seed)
    a = ResMLPPredictor(D, A, hidden=12, depth=2, action_mean=np.full(A, 0.5), action_std=np.full(A, 2.0))
    b = MLPPredictor(D, A, hidden=10)
    with torch.no_grad():
        for p in b.parameters():  # off the identity, so the two members differ
            p.add_(0.3 * torch.randn_like(p))
    return a.double().eval(), b.double().eval()


def test_ensemble_is_the_weighted_mean_and_survives_a_checkpoint(tmp_path):
    a, b = _members()
    ens = EnsemblePredictor([a, b], weights=[1.0, 3.0]).double().eval()
    assert ens.weights == [0.25, 0.75]
    g = torch.Generator().manual_seed(1)
    z, u = torch.randn(7, 5, generator=g, dtype=torch.float64), torch.randn(7, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        want = 0.25 * a(z, u) + 0.75 * b(z, u)
        got = ens(z, u)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-15)
    assert (a(z, u) - b(z, u)).abs().max() > 1e-2  # the weights matter
    save_checkpoint(tmp_path / "ens", {"predictor": ens})
    back = load_checkpoint(tmp_path / "ens")["predictor"].double().eval()
    assert isinstance(back, EnsemblePredictor) and back.weights == ens.weights
    with torch.no_grad():
        torch.testing.assert_close(back(z, u), got, rtol=0, atol=0)
    rebuilt = build_predictor(ens.config())  # the config alone rebuilds the architecture and the action stats
    assert [type(m) for m in rebuilt.members] == [ResMLPPredictor, MLPPredictor]
    np.testing.assert_array_equal(rebuilt.members[0].action_norm.mean.numpy(), np.full(3, 0.5))


def test_ensemble_transition_jacobians_match_finite_differences_and_are_traced():
    rng = np.random.default_rng(3)
    D, A, T = 5, 3, 5
    ens = EnsemblePredictor(_members(D, A), weights=[2.0, 1.0]).double().eval()
    transition_checks.assert_jacobians_match_finite_differences(ens, D, A, rng)
    transition_checks.assert_batched_linearization_matches_one_by_one(ens, D, A, T, rng)


@pytest.mark.parametrize(
    "members, weights, match",
    [
        ([], None, "at least one member"),
        ("dims", None, "disagree"),
        ("two", [1.0], "2 positive finite"),
        ("two", [1.0, 0.0], "positive finite"),
        ("two", [1.0, float("nan")], "positive finite"),
        ("nested", None, "not an ensemble"),
        ([torch.nn.Linear(2, 2)], None, "not a predictor"),
    ],
)
def test_bad_ensembles_are_refused(members, weights, match):
    a, b = _members()
    if members == "dims":
        members = [a, MLPPredictor(5, 4)]
    elif members == "two":
        members = [a, b]
    elif members == "nested":
        members = [a, EnsemblePredictor([b])]
    with pytest.raises(JlawError, match=match):
        EnsemblePredictor(members, weights)


def test_ensemble_script_keeps_the_encoder_and_refuses_another(tmp_path):
    mod = experiment_script("world_model_ensemble")
    base = build_world_model(2, encoder=TINY_CNN, predictor=dict(hidden=8), frameskip=2, seed=0)
    other = build_world_model(2, encoder=TINY_CNN, predictor=dict(hidden=8), frameskip=2, seed=1)
    save_checkpoint(tmp_path / "base", base, meta={"note": "base"})
    refit = build_world_model(2, encoder=TINY_CNN, predictor=dict(hidden=8), frameskip=2, seed=2)
    refit.encoder.load_state_dict(base.encoder.state_dict())
    save_checkpoint(tmp_path / "refit", refit, meta={"refit": {"seed": 2, "curve": [1, 2]}})
    save_checkpoint(tmp_path / "other", other)
    out = tmp_path / "ens"
    assert mod.main(["--checkpoint", str(tmp_path / "base"), "--members", str(tmp_path / "base"),
                     str(tmp_path / "refit"), "-o", str(out)]) == 0  # fmt: skip
    ck = load_checkpoint(out)
    assert mod.encoder_digest(ck["encoder"]) == mod.encoder_digest(base.encoder)
    assert ck.meta["note"] == "base" and [m["refit"] for m in ck.meta["ensemble"]] == [{}, {"seed": 2}]
    wm = ck.world_model()
    assert wm.frameskip == 2 and isinstance(wm.predictor, EnsemblePredictor)
    z, u = torch.randn(4, 8), torch.randn(4, 4)
    with torch.no_grad():
        want = 0.5 * base.eval().predictor(z, u) + 0.5 * refit.eval().predictor(z, u)
        torch.testing.assert_close(wm.eval().transition()(z, u), want)
    args = ["--checkpoint", str(tmp_path / "base"), "--members", str(tmp_path / "other"), "-o", str(tmp_path / "x")]
    assert mod.main(args) == 2
    assert not (tmp_path / "x").exists()
