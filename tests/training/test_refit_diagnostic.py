"""experiments/world_model_refit_predictor.py: its contact inputs are the block-frame geometry, and a refit with
them starts as the predictor it widens (zero weights on the new inputs)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from clitools import experiment_script

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.predictor import build_predictor


def _squares_recording(path, n_ep: int, T: int, seed: int) -> dict:
    """A recording of moving squares (the square as agent and block) at ``path``; returns moving_squares' arrays."""
    from jlaw_gtsam.data.recording import write_recording
    from jlaw_gtsam.data.squares import moving_squares

    d = moving_squares(n_episodes=n_ep, length=T, size=32, square=8, max_step=3.0, seed=seed)
    eps = []
    for e in range(n_ep):
        rows = slice(e * T, (e + 1) * T)
        pos = d["proprio"][rows]
        state = np.c_[pos, pos, np.zeros((T, 3))].astype(np.float32)
        proprio = np.c_[pos, np.zeros((T, 2), np.float32)]
        eps.append({"pixels": d["pixels"][rows], "action": d["action"][rows], "proprio": proprio, "state": state})
    write_recording(path, eps)
    return d


def test_block_frame_undoes_the_blocks_pose():
    mod = experiment_script("world_model_refit_predictor")
    th, bx, by = 0.7, 10.0, -20.0
    state = torch.tensor([0.0, 0.0, bx, by, math.cos(th), math.sin(th)], dtype=torch.float64)
    local = torch.tensor([[3.0, 2.0], [-1.0, 4.0]], dtype=torch.float64)
    rot = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
    world = local @ rot.T + torch.tensor([bx, by], dtype=torch.float64)
    assert torch.allclose(mod.block_frame(world, state), local, atol=1e-12)
    # (cos, sin) need not be unit length: a latent's read-out of them is not
    assert torch.allclose(mod.block_frame(world, torch.cat([state[:4], 3.0 * state[4:]])), local, atol=1e-12)


def test_contact_refit_starts_as_the_predictor_it_widens():
    mod = experiment_script("world_model_refit_predictor")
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


def test_pushforward_loss_steps_from_the_own_rollout_without_its_gradient():
    """``--pushforward``: from an m-step rollout the loss values are the full rollout's at horizons m + 1..m + R,
    but the gradient stops at the m-step start (the same gradient as starting from that rollout, detached)."""
    from jlaw_gtsam.training.recipe import horizon_losses

    mod = experiment_script("world_model_refit_predictor")
    torch.manual_seed(0)
    pred = build_predictor({"kind": "resmlp", "latent_dim": 4, "action_dim": 3, "hidden": 16, "depth": 1})
    S, L, m, R = 3, 8, 3, 2
    emb, act = torch.randn(S, L, 4), torch.randn(S, L - 1, 3)
    assert all(
        torch.allclose(a, b)
        for a, b in zip(mod.pushforward_losses(pred, emb, act, 0, R), horizon_losses(pred, emb, act, R))
    )
    pf = mod.pushforward_losses(pred, emb, act, m, R)
    full = horizon_losses(pred, emb, act, m + R)
    assert len(pf) == R and all(torch.allclose(a, b) for a, b in zip(pf, full[m:]))

    def grads(loss):
        pred.zero_grad()
        loss.backward()
        return torch.cat([p.grad.flatten() for p in pred.parameters()])

    g_pf = grads(sum(pf))
    with torch.no_grad():  # the m-step rollout by hand, then R steps with gradient from it
        cur = emb[:, :-1]
        for h in range(1, m + 1):
            cur = pred(cur[:, : L - h], act[:, h - 1 :])
    hand, x = [], cur
    for h in range(m + 1, m + R + 1):
        x = pred(x[:, :-1], act[:, h - 1 :])
        hand.append(torch.nn.functional.mse_loss(x, emb[:, h:]))
    assert torch.allclose(g_pf, grads(sum(hand)), atol=1e-6)
    assert not torch.allclose(g_pf, grads(sum(full[m:])), atol=1e-4)  # full backprop differs
    # input noise moves the start, and so the loss
    torch.manual_seed(1)
    assert not torch.isclose(sum(mod.pushforward_losses(pred, emb, act, 0, R, noise=0.5)), sum(full[:R]))


def test_block_frame_branch_starts_as_its_base_and_moves_the_block_in_its_own_frame():
    """``--block-frame``: zero last layer -> the source predictor; a branch that pushes the block by d in the
    block's frame moves it by R(angle) d in the world (read-out and render the identity on a state latent)."""
    mod = experiment_script("world_model_refit_predictor")

    class Same(torch.nn.Module):  # P0(z, a) = z
        latent_dim, action_dim = 6, 10

        def forward(self, z, a):
            return z

    pred = mod.LatentBlockFramePredictor(Same(), torch.nn.Identity(), torch.nn.Identity(), n_raw=10, hidden=8)
    th = 0.6
    z = torch.tensor([[100.0, 50.0, 200.0, 210.0, math.cos(th), math.sin(th)]], dtype=torch.float64)
    a = torch.rand(1, 10, dtype=torch.float64) * 300
    pred = pred.double()
    assert torch.allclose(pred(z, a), z)
    with torch.no_grad():
        pred.mlp.net[-1].bias.copy_(torch.tensor([0.0, 0.0, 3.0, -1.0, 0.0]) / mod.BLOCK_FRAME_SCALE)
    d = torch.tensor([3.0, -1.0], dtype=torch.float64)
    rot = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
    want = z.clone()
    want[0, 2:4] += rot @ d
    assert torch.allclose(pred(z, a), want, atol=1e-9)
    with torch.no_grad():  # a turn of 0.1 rad of the block
        pred.mlp.net[-1].bias.copy_(
            torch.tensor([0.0, 0.0, 0.0, 0.0, 0.1], dtype=torch.float64)
        )  # the turn is the raw output
        out = pred(z, a)
    assert math.isclose(math.atan2(out[0, 5], out[0, 4]), th + 0.1, abs_tol=1e-9)
    assert torch.allclose(out[0, :4], z[0, :4])


def test_substep_refit_learns_raw_steps_and_ships_them_composed(tmp_path):
    """``--substeps``: the refit trains a raw-step predictor on frames one raw step apart and saves it composed
    over the k raw actions of a model step, so the checkpoint's predictor takes k x A actions as before. Its
    step must predict the next raw frame, not the frame k raw steps on (which a predictor trained on the
    checkpoint's own frameskip would)."""
    from jlaw_gtsam.models import load_world_model
    from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
    from jlaw_gtsam.models.encoder import build_encoder
    from jlaw_gtsam.models.predictor import SubstepPredictor

    n_ep, T, k = 12, 30, 3
    d = _squares_recording(tmp_path / "train.h5", n_ep, T, seed=0)
    torch.manual_seed(0)
    encoder = build_encoder(
        {
            "kind": "keypoint",
            "image_size": 32,
            "latent_dim": 6,
            "channels": [8, 8],
            "strides": [2, 1],
            "kernels": [3, 3],
            "num_keypoints": 3,
            "mass_maps": 0,
        }
    )
    source = build_predictor({"kind": "resmlp", "latent_dim": 6, "action_dim": 2 * k, "hidden": 16, "depth": 1})
    save_checkpoint(tmp_path / "src", {"encoder": encoder, "predictor": source}, meta={"frameskip": k}, frameskip=k)
    # latents that carry the square (a random encoder's barely move): a fixed linear map of its position,
    # handed to the script through its latent cache
    mod = experiment_script("world_model_refit_predictor")
    pos = d["proprio"].astype(np.float64)
    M = np.random.default_rng(1).normal(size=(2, 6)) / 10.0
    z_all = (pos @ M).astype(np.float32)
    cache = tmp_path / "z.npy"
    np.save(cache, z_all)
    cache.with_suffix(".json").write_text(json.dumps({"encoder": mod.encoder_digest(encoder), "rows": len(z_all)}))
    out = tmp_path / "refit"
    argv = [
        "--checkpoint",
        str(tmp_path / "src"),
        "--train",
        str(tmp_path / "train.h5"),
        "--fresh",
        "--substeps",
        "--zero-init",
        "--hidden",
        "32",
        "--depth",
        "1",
        "--minutes",
        "0.08",
        "--rollout",
        "2",
        "--batch",
        "64",
        "--latents",
        str(cache),
        "-o",
        str(out),
    ]
    then = ["--then-rollout", "4", "--then-minutes", "0.02"]  # the raw step again, at a longer horizon
    assert mod.main(argv + then) == 0
    ck = load_checkpoint(out)
    pred = ck["predictor"]
    assert ck.meta["refit"]["then"]["steps"] > 0 and ck.meta["refit"]["then"]["seg_len"] == 5
    assert isinstance(pred, SubstepPredictor) and pred.substeps == k and pred.action_dim == 2 * k
    assert pred.step.action_dim == 2 and ck.meta["refit"]["substeps"] is True
    assert load_world_model(out).frameskip == k
    z = torch.as_tensor(z_all).reshape(n_ep, T, -1)
    a = torch.as_tensor(d["action"]).reshape(n_ep, T, -1)
    with torch.no_grad():
        one = pred.step(z[:, :-k], a[:, :-k])
    err_next = float(((one - z[:, 1 : T - k + 1]) ** 2).mean())
    err_k_on = float(((one - z[:, k:]) ** 2).mean())
    err_identity = float(((z[:, :-k] - z[:, 1 : T - k + 1]) ** 2).mean())
    assert err_next < 0.5 * err_identity and err_next < 0.5 * err_k_on
    # phase 1b again from the substep checkpoint just written: the fresh raw step takes its raw step's shape
    again = tmp_path / "again"
    drop = {"--hidden", "--depth", "-o"}
    argv2 = [x for i, x in enumerate(argv) if x not in drop and (i == 0 or argv[i - 1] not in drop)]
    assert mod.main(["--checkpoint", str(out)] + argv2[2:] + ["-o", str(again)]) == 0
    step2 = load_checkpoint(again)["predictor"].step.config()
    assert (step2["hidden"], step2["depth"]) == (32, 1) and step2["kind"] == "resmlp"
    with pytest.raises(SystemExit):  # a raw-step predictor is a fresh one
        mod.main(argv[:4] + ["--substeps", "-o", str(tmp_path / "x")])
    with pytest.raises(SystemExit):  # ... with its head at zero (the recipe's raw_step_predictor)
        mod.main(argv[:4] + ["--fresh", "--substeps", "-o", str(tmp_path / "x")])


def test_refit_reads_pixels_only_to_encode_and_passes_its_weight_decay(tmp_path, monkeypatch):
    """The refit encodes every training frame once, recording after recording, and reads no pixels when its
    latent cache holds them (8 recordings of 96 px frames are 9 GB); ``--wd`` is phase 1b's weight decay and
    ``--dropout`` the raw step's, and the record counts the training frames (the data curve's x)."""
    from jlaw_gtsam.models.checkpoint import save_checkpoint
    from jlaw_gtsam.models.encoder import build_encoder, encode

    k, T = 2, 12
    paths = [str(tmp_path / f"r{i}.h5") for i in range(2)]
    for i, n_ep in enumerate((3, 2)):
        _squares_recording(paths[i], n_ep, T, seed=i)
    torch.manual_seed(0)
    encoder = build_encoder(
        {"kind": "keypoint", "image_size": 32, "latent_dim": 6, "channels": [8], "strides": [2], "kernels": [3],
         "num_keypoints": 3, "mass_maps": 0}
    )  # fmt: skip
    mod = experiment_script("world_model_refit_predictor")
    pixels = mod.load_pixels(paths)
    assert pixels.shape[0] == 5 * T
    cache = tmp_path / "z.npy"
    z, cpu = mod.latents_for(encoder, paths, 5 * T, cache, "tag")
    assert np.array_equal(z, encode(encoder, pixels).astype(np.float32)) and cpu > 0
    monkeypatch.setattr(mod, "load_pixels", lambda p: pytest.fail("pixels read although the cache holds them"))
    z2, cpu2 = mod.latents_for(encoder, paths, 5 * T, cache, "tag")
    assert np.array_equal(z, z2) and cpu2 == 0.0
    with pytest.raises(SystemExit, match="another encoder or recording set"):
        mod.latents_for(encoder, paths[:1], 3 * T, cache, "tag")
    source = build_predictor({"kind": "resmlp", "latent_dim": 6, "action_dim": 2 * k, "hidden": 8, "depth": 1})
    save_checkpoint(tmp_path / "src", {"encoder": encoder, "predictor": source}, meta={"frameskip": k}, frameskip=k)
    seen = {}

    def capture(holder, seg, z, cfg, **kw):
        seen["wd"], seen["dropout"] = cfg.wd_pred, cfg.substep_dropout
        return {"steps": 0, "cpu_seconds": 0.0, "curve": []}

    monkeypatch.setattr(mod, "fit_predictor", capture)
    cache.with_suffix(".json").write_text(json.dumps({"encoder": mod.encoder_digest(encoder), "rows": 5 * T}))
    argv = ["--checkpoint", str(tmp_path / "src"), "--train", *paths, "--latents", str(cache), "--minutes", "0.01"]
    assert mod.main(argv + ["--wd", "0.25", "--json", str(tmp_path / "r.json")]) == 0 and seen["wd"] == 0.25
    refit = json.loads((tmp_path / "r.json").read_text())["refit"]
    assert refit["wd"] == 0.25 and refit["train_frames"] == 5 * T
    assert mod.main(argv) == 0 and seen["wd"] == 0.0 and seen["dropout"] == 0.0
    raw = ["--fresh", "--substeps", "--zero-init", "--json", str(tmp_path / "d.json")]
    assert mod.main(argv + raw + ["--dropout", "0.2"]) == 0 and seen["dropout"] == 0.2
    assert json.loads((tmp_path / "d.json").read_text())["refit"]["dropout"] == 0.2
    with pytest.raises(SystemExit):  # dropout shapes the raw-step predictor only
        mod.main(argv + ["--dropout", "0.2"])

    # --steps: phase 1b's step budget reaches the recipe (and the record), --device where it runs; with
    # --minutes it is refused, and so is a CUDA device torch does not see
    def capture_budget(holder, seg, z, cfg, **kw):
        seen["steps"], seen["minutes"], seen["device"] = cfg.predictor_steps, cfg.predictor_minutes, cfg.device
        return {"steps": cfg.predictor_steps or 0, "cpu_seconds": 0.0, "curve": []}

    monkeypatch.setattr(mod, "fit_predictor", capture_budget)
    stepped = argv[:-2] + ["--steps", "9", "--device", "cpu", "--json", str(tmp_path / "s.json")]
    assert mod.main(stepped) == 0 and (seen["steps"], seen["minutes"], seen["device"]) == (9, None, "cpu")
    refit = json.loads((tmp_path / "s.json").read_text())["refit"]
    assert refit["steps"] == 9 and refit["minutes"] is None
    assert mod.main(argv) == 0 and (seen["steps"], seen["minutes"]) == (None, 0.01)
    with pytest.raises(SystemExit):
        mod.main(argv + ["--steps", "9"])
    if not torch.cuda.is_available():
        with pytest.raises(JlawError, match="torch sees no CUDA device"):
            mod.main(stepped[:-4] + ["--device", "cuda"])
