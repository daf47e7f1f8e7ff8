"""experiments/world_model_refit_predictor.py: its contact inputs are the block-frame geometry, and a refit with
them starts as the predictor it widens (zero weights on the new inputs)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import torch

from jlaw_gtsam.models.predictor import build_predictor

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "world_model_refit_predictor.py"


def _script():
    spec = importlib.util.spec_from_file_location("world_model_refit_predictor", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_block_frame_undoes_the_blocks_pose():
    mod = _script()
    th, bx, by = 0.7, 10.0, -20.0
    state = torch.tensor([0.0, 0.0, bx, by, math.cos(th), math.sin(th)], dtype=torch.float64)
    local = torch.tensor([[3.0, 2.0], [-1.0, 4.0]], dtype=torch.float64)
    rot = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
    world = local @ rot.T + torch.tensor([bx, by], dtype=torch.float64)
    assert torch.allclose(mod.block_frame(world, state), local, atol=1e-12)
    # (cos, sin) need not be unit length: a latent's read-out of them is not
    assert torch.allclose(mod.block_frame(world, torch.cat([state[:4], 3.0 * state[4:]])), local, atol=1e-12)


def test_contact_refit_starts_as_the_predictor_it_widens():
    mod = _script()
    rng = np.random.default_rng(0)
    D, k, n = 8, 2, 300
    torch.manual_seed(0)
    base = build_predictor({"kind": "resmlp", "latent_dim": D, "action_dim": 2 * k, "hidden": 16, "depth": 1})
    base.set_action_stats(rng.normal(size=2 * k), rng.uniform(0.5, 2.0, size=2 * k))
    z = rng.normal(size=(n, D)).astype(np.float32)
    state = np.c_[rng.normal(size=(n, 4)) * 50, rng.uniform(-np.pi, np.pi, n)]
    actions = (rng.normal(size=(n, 2)) * 50).astype(np.float32)
    ep_len = np.array([150, 150])
    zt, at = torch.as_tensor(z[:20]), torch.as_tensor(rng.normal(size=(20, 2 * k)) * 50, dtype=torch.float32)
    widened = mod.contact_predictor(base, z, state, actions, ep_len, k, fresh=False)
    with torch.no_grad():
        assert torch.allclose(widened(zt, at), base(zt, at), atol=1e-5)
        e = widened.extra(zt, at)
        assert e.shape == (20, 2 + 2 * k) and torch.isfinite(e).all()
    fresh = mod.contact_predictor(base, z, state, actions, ep_len, k, fresh=True)
    with torch.no_grad():
        assert not torch.allclose(fresh(zt, at), base(zt, at), atol=1e-3)
    # its probe is the least-squares read-out of the state features from z (plus a bias)
    f = mod.state_features(state)
    X = np.c_[z, np.ones(n)]
    beta = np.linalg.lstsq(X, f, rcond=None)[0]
    assert np.allclose(widened.W.numpy(), beta[:-1], atol=1e-3) and np.allclose(widened.b.numpy(), beta[-1], atol=1e-3)
