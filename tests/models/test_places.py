"""The place model's proposal rules: odometry gate, gap, stride, causality, and its plain-data round trip."""

from __future__ import annotations

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.loops import LoopModel
from jlaw_gtsam.models.places import PlaceModel, fit_place_model


def near_model(D=3, threshold=0.5) -> LoopModel:
    """p = sigmoid(2 - 4 ||z_i - z_j||^2 ...): close latents are revisits."""
    return LoopModel(-4 * np.ones(D + 1), 2.0, np.zeros(D + 1), np.ones(D + 1), threshold)


def line_poses(xs) -> np.ndarray:
    P = np.tile(np.eye(4), (len(xs), 1, 1))
    P[:, 0, 3] = xs
    return P


def test_proposals_respect_gap_gate_stride_and_are_causal():
    n = 30
    xs = np.r_[np.linspace(0, 3, 15), np.linspace(3, 0, 15)]  # out and back along x
    z = np.c_[xs, np.zeros(n), np.zeros(n)]
    pm = PlaceModel(near_model(), min_gap=6, stride=2, gate_distance=0.3, gate_angle_deg=30)
    props = pm.propose(z, line_poses(xs))
    assert props and all(j - i >= 6 and j % 2 == 0 for i, j, _ in props)
    assert all(abs(xs[i] - xs[j]) <= 0.3 for i, j, _ in props)
    # a proposal at j uses frames <= j only: the same on a prefix of the sequence
    cut = 22
    assert [p for p in props if p[1] < cut] == pm.propose(z[:cut], line_poses(xs)[:cut])
    # the gate is on the (dead-reckoned) poses, not the latents: poses far apart give no proposal
    assert pm.propose(z, line_poses(np.arange(n) * 1.0)) == []


def test_round_trip_fit_and_validation():
    pm = PlaceModel(near_model(threshold=0.7), min_gap=5)
    back = PlaceModel.from_dict(pm.to_dict())
    assert back.to_dict() == pm.to_dict() and back.latent_dim == 3
    with pytest.raises(JlawError, match="malformed"):
        PlaceModel.from_dict({"min_gap": 3})
    with pytest.raises(JlawError, match="min_gap"):
        PlaceModel(near_model(), min_gap=0)
    rng = np.random.default_rng(0)
    zi = rng.normal(size=(200, 3))
    same = rng.random(200) < 0.5
    zj = np.where(same[:, None], zi + 0.05 * rng.normal(size=(200, 3)), rng.normal(size=(200, 3)))
    fitted = fit_place_model((zi, zj, same.astype(float)), min_gap=7)
    assert fitted.min_gap == 7
    p = fitted.loop.prob(zi, zj) >= fitted.loop.threshold
    assert (p == same).mean() > 0.9
    with pytest.raises(JlawError, match="latents must be"):
        fitted.propose(np.zeros((5, 2)), line_poses(np.zeros(5)))
