"""experiments/world_model_state_oracle.py --equivariant: its predictor commutes with moving the whole scene
(a rotation and a shift of the agent, the block and the action targets) and starts as the identity."""

from __future__ import annotations

import math

import numpy as np
import torch
from clitools import experiment_script


def _z(pred, s):
    """(N, 5) world state (agent x, y, block x, y, angle) -> the oracle's z-scored latent."""
    f = torch.cat([s[:, :4], torch.cos(s[:, 4:5]), torch.sin(s[:, 4:5])], -1)
    return (f - pred.mean.double()) / pred.std.double()


def _world(pred, z):
    return z * pred.std.double() + pred.mean.double()


def test_block_frame_predictor_commutes_with_moving_the_scene():
    mod = experiment_script("world_model_state_oracle")
    mean, std = np.array([256.0, 256, 256, 256, 0, 0]), np.array([100.0, 90, 80, 110, 0.7, 0.7])
    pred = mod.BlockFramePredictor(mean, std, n_raw=10, hidden=32, depth=2).double()
    torch.manual_seed(0)
    torch.nn.init.normal_(pred.mlp[-1].weight, std=0.3)  # a non-trivial map (it starts at zero)
    rng = np.random.default_rng(1)
    s = torch.as_tensor(np.c_[rng.uniform(100, 400, (6, 4)), rng.uniform(-3, 3, 6)])
    targets = torch.as_tensor(rng.uniform(100, 400, (6, 5, 2)))
    out = _world(pred, pred(_z(pred, s), targets.reshape(6, -1)))
    assert (out[:, :4] - s[:, :4]).abs().max() > 1.0  # it does move things

    phi, centre, shift = 0.9, torch.tensor([256.0, 256.0]), torch.tensor([13.0, -7.0])
    rot = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=torch.float64)

    def move(p):
        return (p - centre) @ rot.T + centre + shift

    s2 = torch.cat([move(s[:, :2]), move(s[:, 2:4]), s[:, 4:5] + phi], -1)
    out2 = _world(pred, pred(_z(pred, s2), move(targets).reshape(6, -1)))
    assert torch.allclose(out2[:, :2], move(out[:, :2]), atol=1e-8)
    assert torch.allclose(out2[:, 2:4], move(out[:, 2:4]), atol=1e-8)
    turn = torch.atan2(out2[:, 5], out2[:, 4]) - torch.atan2(out[:, 5], out[:, 4]) - phi
    assert torch.allclose(
        torch.remainder(turn + math.pi, 2 * math.pi) - math.pi, torch.zeros(6, dtype=torch.float64), atol=1e-8
    )


def test_block_frame_predictor_starts_as_the_identity():
    mod = experiment_script("world_model_state_oracle")
    mean, std = np.array([256.0, 256, 256, 256, 0, 0]), np.array([100.0, 90, 80, 110, 0.7, 0.7])
    pred = mod.BlockFramePredictor(mean, std, n_raw=10, hidden=32, depth=2).double()
    rng = np.random.default_rng(2)
    s = torch.as_tensor(np.c_[rng.uniform(100, 400, (4, 4)), rng.uniform(-3, 3, 4)])
    z = _z(pred, s)
    assert torch.allclose(pred(z, torch.as_tensor(rng.uniform(0, 500, (4, 10)))), z, atol=1e-10)
