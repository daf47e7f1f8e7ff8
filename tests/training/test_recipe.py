"""The world-model recipe through its real code path on a task the test makes: a tiny moving-square video.

`train_pusht_world_model` (segments, rollout loss, SIGReg per latent part, Phase 2, checkpoint) must give a
predictor that beats the identity on held-out episodes, with latents that still see the square (a predictable
but blind encoder does not count)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.recording import write_recording
from jlaw_gtsam.data.squares import moving_squares
from jlaw_gtsam.eval.world_model import evaluate_world_model, fit_probe, r2_score
from jlaw_gtsam.models import load_world_model
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.models.predictor import build_predictor
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.pipelines.pusht_train import train_pusht_world_model
from jlaw_gtsam.training.recipe import PREDICTOR_PRECISIONS as PRECISIONS
from jlaw_gtsam.training.recipe import RecipeConfig, Segments, train_world_model

LENGTH = 24
TINY_ENCODER = dict(
    image_size=32,
    latent_dim=8,
    channels=(8, 8),
    strides=(2, 1),
    kernels=(3, 3),
    num_keypoints=4,
    sharp_keypoints=2,
    mass_maps=0,  # one grey square: nothing for colour classes to separate (the CLI tests run them on PushT)
)
TINY_PREDICTOR = dict(hidden=32, depth=1)


def squares_recording(path, seed: int, episodes: int) -> dict:
    d = moving_squares(n_episodes=episodes, length=LENGTH, size=32, square=8, max_step=3.0, seed=seed)
    eps = []
    for e in range(episodes):
        rows = slice(e * LENGTH, (e + 1) * LENGTH)
        # proprio: the square's corner and zero velocity (the recorder's 4 columns)
        proprio = np.c_[d["proprio"][rows], np.zeros((LENGTH, 2), np.float32)]
        eps.append({"pixels": d["pixels"][rows], "action": d["action"][rows], "proprio": proprio})
    write_recording(path, eps)
    return d


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("recipe")
    squares_recording(tmp / "train.h5", 0, 24)
    val = squares_recording(tmp / "val.h5", 1, 8)
    cfg = RecipeConfig(
        minutes=None, steps=200, frameskip=2, segments=8, seg_len=5, rollout=2, warmup=20, lr=3e-3, log_every=10
    )
    meta = train_pusht_world_model(
        [tmp / "train.h5"],
        tmp / "ck",
        val=[tmp / "val.h5"],
        config=cfg,
        encoder=TINY_ENCODER,
        predictor=TINY_PREDICTOR,
        decoder_steps=20,
        progress=False,
        plot=str(tmp / "curves.png"),
        warn=lambda m: None,
    )
    return tmp, meta, val


def test_tiny_run_beats_identity_on_held_out_episodes_and_sees_the_square(trained):
    tmp, meta, val = trained
    model = load_world_model(tmp / "ck")
    assert model.frameskip == 2 and load_checkpoint(tmp / "ck").config["frameskip"] == 2
    rec = {k: val[k] for k in ("pixels", "action", "ep_len")}
    res = evaluate_world_model(model, rec, steps=(1, 4))
    assert res["one_step_ratio"] < 0.5, res  # the identity scores 1
    assert res["rollout_ratio_4"] < 0.7, res
    assert meta["val"]["val"]["one_step_ratio"] == pytest.approx(res["one_step_ratio"], rel=1e-6)
    # the latents see where the square is (episode-split linear probe)
    z = model.encode(val["pixels"])
    ep = np.repeat(np.arange(8), LENGTH)
    probe, _ = fit_probe(z[ep < 4], val["proprio"][ep < 4], ep[ep < 4])
    assert r2_score(probe(z[ep >= 4]), val["proprio"][ep >= 4]) > 0.8


def test_the_checkpoint_meta_holds_the_run(trained):
    tmp, meta, _ = trained
    ck = load_checkpoint(tmp / "ck")
    m = ck.meta
    assert m["steps"] == 200 and m["frameskip"] == 2 and m["train_cpu_seconds"] > 0 and m["train_wall_seconds"] > 0
    assert m["args"]["rollout"] == 2 and m["args"]["encoder"]["kind"] == "keypoint"
    assert m["args"]["predictor"]["kind"] == "resmlp" and m["train_episodes"] == 24
    assert len(m["curves"]["train"]) == 20 and m["curves"]["val"][-1]["final"] is True
    assert set(ck.components) == {"encoder", "predictor", "decoder"}
    assert (tmp / "curves.png").stat().st_size > 1000


def test_stop_if_no_gain_stops_and_validation_time_is_not_budgeted():
    d = moving_squares(n_episodes=4, length=LENGTH, size=32, square=8, seed=3)
    model = build_world_model(
        2, encoder={"kind": "keypoint", **TINY_ENCODER}, predictor={"kind": "resmlp", **TINY_PREDICTOR}, frameskip=2
    )
    seg = Segments(d["pixels"], d["action"], d["ep_len"], 5, 2)
    calls = []

    def validate(m, final):
        calls.append(final)
        return {"val": {"one_step_ratio": 2.0}}

    cfg = RecipeConfig(
        minutes=None, steps=12, frameskip=2, segments=4, rollout=2, eval_every=1e-9, stop_if_no_gain=True
    )
    res = train_world_model(model, seg, cfg, validate=validate, progress=False)
    # the first validations fall in the first quarter; the first one after it stops the run
    assert res.stopped_early and res.steps == 3 and calls == [False] * 3
    assert len(res.val_curve) == len(calls) and res.eval_seconds > 0
    assert all(math.isfinite(x) for x in res.losses)


def test_precomputed_mass_features_train_exactly_as_computing_them_every_step():
    """The weight-free mass-map part, computed once per frame (`constant_features`), must give the run that
    computes it in every step: same losses, same weights."""
    from jlaw_gtsam.models.encoder import constant_features

    d = moving_squares(n_episodes=4, length=LENGTH, size=32, square=8, seed=5)
    enc = {
        "kind": "keypoint",
        **TINY_ENCODER,
        "latent_dim": 13,
        "normalize_heatmaps": True,
        "moments": True,
        "split_heads": True,
        "mass_maps": 3,
        "mass_keep": 1,
    }
    runs, models = [], []
    for cached in (False, True):
        model = build_world_model(
            2, encoder={**enc, "mass_head": "fixed"}, predictor={"kind": "resmlp", **TINY_PREDICTOR}, frameskip=2
        )
        model.encoder.fit_mass_maps(d["pixels"][::7], seed=0)
        feats = constant_features(model.encoder, d["pixels"], batch_size=13) if cached else None
        if cached:
            assert feats.shape == (len(d["pixels"]), 9) and feats.dtype == np.float32 and feats.std() > 0.1
        seg = Segments(d["pixels"], d["action"], d["ep_len"], 3, 2, features=feats)
        cfg = RecipeConfig(minutes=None, steps=6, frameskip=2, segments=4, seg_len=3, rollout=2, warmup=2)
        runs.append((train_world_model(model, seg, cfg, progress=False).losses, model.state_dict()))
        models.append(model)
    (plain, w0), (cached, w1) = runs
    np.testing.assert_allclose(cached, plain, rtol=1e-5)
    # the heatmaps' biases are softmax-invariant: their gradient is round-off that Adam scales up, so compare
    # what the two models compute, not every weight
    probe = torch.from_numpy(d["pixels"][::5])
    with torch.no_grad():
        torch.testing.assert_close(models[0].encoder(probe), models[1].encoder(probe), atol=1e-5, rtol=0)
        assert max(float((w0[k] - w1[k]).abs().max()) for k in w0 if not k.endswith("heat.bias")) < 1e-6
    model = build_world_model(2, encoder=enc, predictor={"kind": "resmlp", **TINY_PREDICTOR}, frameskip=2)
    model.encoder.fit_mass_maps(d["pixels"][::7], seed=0)
    frames = torch.from_numpy(d["pixels"][:6])
    given = model.encoder(frames, mass_features=model.encoder.constant_features(frames))
    torch.testing.assert_close(given, model.encoder(frames))
    with pytest.raises(JlawError, match="mass_features must have shape"):
        model.encoder(frames, mass_features=torch.zeros(6, 4))
    with pytest.raises(JlawError, match="rows"):
        Segments(d["pixels"], d["action"], d["ep_len"], 3, 2, features=feats[:-1])
    plain_enc = build_world_model(2, encoder={"kind": "keypoint", **TINY_ENCODER}, frameskip=2).encoder
    assert constant_features(plain_enc, d["pixels"][:4]) is None


def test_phase_1b_fits_the_predictor_on_frozen_latents_and_lowers_its_held_out_error(tmp_path):
    """A short joint run leaves the predictor under-fitted; phase 1b (`fit_predictor`) must lower its one-step
    error on held-out episodes (scored by `evaluate_world_model`, the same metric as eval-model) and must not
    touch the encoder."""
    from jlaw_gtsam.models.encoder import encode
    from jlaw_gtsam.training.recipe import fit_predictor

    d = moving_squares(n_episodes=16, length=LENGTH, size=32, square=8, max_step=3.0, seed=7)
    val = moving_squares(n_episodes=6, length=LENGTH, size=32, square=8, max_step=3.0, seed=8)
    model = build_world_model(
        2, encoder={"kind": "keypoint", **TINY_ENCODER}, predictor={"kind": "resmlp", **TINY_PREDICTOR}, frameskip=2
    )
    seg = Segments(d["pixels"], d["action"], d["ep_len"], 3, 2)
    cfg = RecipeConfig(minutes=None, steps=60, frameskip=2, segments=8, seg_len=3, rollout=2, warmup=10, lr=3e-3)
    train_world_model(model, seg, cfg, progress=False)
    rec = {k: val[k] for k in ("pixels", "action", "ep_len")}
    before = evaluate_world_model(model, rec, steps=(1,))["one_step_ratio"]
    enc_before = {k: v.clone() for k, v in model.encoder.state_dict().items()}
    z = encode(model.encoder, d["pixels"]).astype(np.float32)
    phase_1b = {"predictor_minutes": 0.1, "predictor_segments": 64, "warmup": 10}
    phase_1b.update(predictor_starts="all", predictor_substeps=False)  # refine the phase-1 predictor itself
    cfg_1b = RecipeConfig(**{**cfg.__dict__, **phase_1b})
    info = fit_predictor(model, seg, z, cfg_1b, progress=False)
    after = evaluate_world_model(model, rec, steps=(1,))["one_step_ratio"]
    assert info["steps"] > 20 and info["cpu_seconds"] >= 6.0 and info["curve"]
    assert after < 0.8 * before, (before, after)
    assert all(torch.equal(enc_before[k], v) for k, v in model.encoder.state_dict().items())
    with pytest.raises(JlawError, match="rows"):
        fit_predictor(model, seg, z[:-1], cfg_1b, progress=False)
    with pytest.raises(JlawError, match="predictor_lr"):
        RecipeConfig(predictor_lr=0.0).validate()


def test_phase_1b_horizon_is_its_own_and_its_loss_matches_a_hand_rollout():
    """``predictor_rollout`` beyond ``seg_len`` - 1: phase 1b must draw longer segments and its first logged loss
    must be the mean over h = 1..R of the h-step open-loop MSE, computed here segment by segment with loops."""
    from jlaw_gtsam.training.recipe import fit_predictor

    class Linear(torch.nn.Module):  # P(z, a) = W z + V a on any leading shape
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3 + 4, 3)

        def forward(self, z, a):
            return self.lin(torch.cat([z, a], -1))

    torch.manual_seed(0)
    d = moving_squares(n_episodes=6, length=LENGTH, size=32, square=8, max_step=3.0, seed=3)
    z = np.cumsum(np.random.default_rng(0).normal(size=(len(d["pixels"]), 3)), 0).astype(np.float32)
    seg = Segments(d["pixels"], d["action"], d["ep_len"], 3, 2)
    R, S = 6, 5
    cfg = RecipeConfig(
        minutes=None,
        steps=1,
        frameskip=2,
        seg_len=3,
        rollout=2,
        predictor_rollout=R,
        predictor_minutes=0.002,
        predictor_segments=S,
        predictor_starts="all",
        predictor_substeps=False,
        predictor_precision="fp32",  # the hand rollout below is float32
        log_every=1,
        warmup=1,
    )
    model = type("M", (), {"predictor": Linear()})()
    pred = model.predictor
    lin0 = {k: v.clone() for k, v in pred.state_dict().items()}
    info = fit_predictor(model, seg, z, cfg, progress=False)
    assert info["rollout"] == R and info["seg_len"] == R + 1
    starts = seg.with_length(R + 1).draw(S, np.random.default_rng([cfg.seed, 1]))  # phase 1b's first batch
    pred.load_state_dict(lin0)
    per_h = []
    with torch.no_grad():
        for h in range(1, R + 1):
            errs = []
            for r in starts:
                for i in range(R + 1 - h):
                    cur = torch.from_numpy(z[r + 2 * i])
                    for j in range(i, i + h):
                        a = torch.from_numpy(d["action"][r + 2 * j : r + 2 * j + 2].reshape(-1))
                        cur = pred(cur, a)
                    errs.append(((cur - torch.from_numpy(z[r + 2 * (i + h)])) ** 2).mean())
            per_h.append(float(torch.stack(errs).mean()))
    first = info["curve"][0]
    assert first["step"] == 1
    assert math.isclose(first["pred"], sum(per_h) / R, rel_tol=1e-5), (first["pred"], per_h)
    assert math.isclose(first["hK"], per_h[-1], rel_tol=1e-5) and math.isclose(first["h1"], per_h[0], rel_tol=1e-5)
    # horizons beyond phase 1's rollout (2) weighed 0.25 each against 1: the same batch, the weighted mean
    pred.load_state_dict(lin0)
    weighted = fit_predictor(model, seg, z, replace(cfg, predictor_long_weight=0.25), progress=False)
    w = [1.0, 1.0] + [0.25] * (R - 2)
    expected = sum(wi * x for wi, x in zip(w, per_h)) / sum(w)
    assert weighted["long_weight"] == 0.25 and info["long_weight"] == 1.0
    assert math.isclose(weighted["curve"][0]["pred"], expected, rel_tol=1e-5), (weighted["curve"][0], expected)
    assert not math.isclose(expected, sum(per_h) / R, rel_tol=1e-3)  # the weights change this loss
    # an extra loss (the research hook) is added to the step's loss and sees the batch's latents and actions
    pred.load_state_dict(lin0)
    seen = []

    def extra(p, emb, act, rng):
        seen.append((p, tuple(emb.shape), tuple(act.shape), isinstance(rng, np.random.Generator)))
        return torch.tensor(1.0)

    plus = fit_predictor(model, seg, z, cfg, progress=False, extra_loss=extra)
    assert seen[0] == (pred, (S, R + 1, 3), (S, R, 4), True)
    assert math.isclose(plus["curve"][0]["pred"], sum(per_h) / R + 1.0, rel_tol=1e-5)
    # rollouts from each segment's first frame only: the same batch, the hand loop with i = 0
    pred.load_state_dict(lin0)
    per_h0 = []
    with torch.no_grad():
        for h in range(1, R + 1):
            errs = []
            for r in starts:
                cur = torch.from_numpy(z[r])
                for j in range(h):
                    cur = pred(cur, torch.from_numpy(d["action"][r + 2 * j : r + 2 * j + 2].reshape(-1)))
                errs.append(((cur - torch.from_numpy(z[r + 2 * h])) ** 2).mean())
            per_h0.append(float(torch.stack(errs).mean()))
    first_only = fit_predictor(model, seg, z, replace(cfg, predictor_starts="first"), progress=False)
    got = first_only["curve"][0]
    assert first_only["starts"] == "first" and info["starts"] == "all"
    assert math.isclose(got["pred"], sum(per_h0) / R, rel_tol=1e-5), (got, per_h0)
    assert math.isclose(got["h1"], per_h0[0], rel_tol=1e-5) and math.isclose(got["hK"], per_h[-1], rel_tol=1e-5)
    assert not math.isclose(sum(per_h0) / R, sum(per_h) / R, rel_tol=1e-3)  # the starts change this loss
    with pytest.raises(JlawError, match="predictor_starts"):
        RecipeConfig(predictor_starts="every").validate()
    assert RecipeConfig(predictor_substeps=False).validate().predictor_rollout == 4  # None: phase 1's rollout
    assert RecipeConfig().validate().predictor_rollout == 40  # ... 2 x 4 x 5 raw steps with the default substeps
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(JlawError, match="predictor_long_weight"):
            RecipeConfig(predictor_long_weight=bad).validate()
    with pytest.raises(JlawError, match="predictor_rollout"):
        RecipeConfig(predictor_rollout=0).validate()


def test_phase_1b_substeps_fit_a_raw_step_predictor_and_compose_it_over_the_model_step():
    """``predictor_substeps``: phase 1b builds a fresh raw-step predictor (head at zero, so its first batch's
    loss is the hold-first MSE of segments one raw step apart, computed here by hand), rolls it out
    2 x ``rollout`` x ``frameskip`` raw steps (the default horizon), must learn the raw step (beat the identity on
    the next raw frame) and leaves the model's P(z, a) as that step composed over the model step's raw actions."""
    from jlaw_gtsam.models.predictor import SubstepPredictor
    from jlaw_gtsam.training.recipe import fit_predictor, phase_1b_segments, raw_step_predictor

    k, R, S = 2, 3, 16
    d = moving_squares(n_episodes=12, length=LENGTH, size=32, square=8, max_step=3.0, seed=5)
    pos = d["proprio"].astype(np.float64)
    z = (pos @ np.random.default_rng(2).normal(size=(2, 6)) / 10.0).astype(np.float32)  # latents of the square
    model = build_world_model(
        2, encoder={"kind": "keypoint", **TINY_ENCODER}, predictor={"kind": "resmlp", **TINY_PREDICTOR}, frameskip=k
    )
    model.predictor = build_predictor({"kind": "resmlp", "latent_dim": 6, "action_dim": 2 * k, "hidden": 8})
    seg = Segments(d["pixels"], d["action"], d["ep_len"], R + 1, k)
    cfg = RecipeConfig(
        minutes=None,
        steps=1,
        frameskip=k,
        seg_len=R + 1,
        rollout=R,
        predictor_minutes=0.05,
        predictor_segments=S,
        predictor_starts="first",
        predictor_substeps=True,
        substep_hidden=24,
        log_every=1,
        warmup=5,
        predictor_lr=3e-3,
    ).validate()
    H = 2 * R * k  # the default horizon: twice phase 1's time span, in raw steps
    assert cfg.predictor_rollout == H
    raw_seg = phase_1b_segments(seg, cfg)
    assert (raw_seg.k, raw_seg.L) == (1, H + 1)
    step0 = raw_step_predictor(model.predictor, d["action"], cfg)
    with torch.no_grad():  # head at zero: the identity
        zt = torch.from_numpy(z[:5])
        assert torch.equal(step0(zt, torch.from_numpy(d["action"][:5])), zt)
    starts = raw_seg.draw(S, np.random.default_rng([cfg.seed, 1]))  # phase 1b's first batch
    hold = [float(np.mean((z[starts + h] - z[starts]) ** 2)) for h in range(1, H + 1)]
    info = fit_predictor(model, seg, z, cfg, progress=False)
    assert (info["rollout"], info["seg_len"], info["substeps"]) == (H, H + 1, k)
    assert math.isclose(info["curve"][0]["pred"], sum(hold) / len(hold), rel_tol=1e-5)
    pred = model.predictor
    assert isinstance(pred, SubstepPredictor) and pred.substeps == k and pred.action_dim == 2 * k
    assert pred.step.action_dim == 2 and pred.step.config()["hidden"] == 24
    zz, aa = torch.from_numpy(z), torch.from_numpy(d["action"]).float()
    ok = np.concatenate([np.arange(e * LENGTH, (e + 1) * LENGTH - k) for e in range(12)])
    with torch.no_grad():
        err_step = float(((pred.step(zz[ok], aa[ok]) - zz[ok + 1]) ** 2).mean())
        err_model = float(((pred(zz[ok], torch.cat([aa[ok], aa[ok + 1]], -1)) - zz[ok + k]) ** 2).mean())
    identity, identity_k = float(((zz[ok] - zz[ok + 1]) ** 2).mean()), float(((zz[ok] - zz[ok + k]) ** 2).mean())
    assert err_step < 0.5 * identity and err_model < 0.5 * identity_k, (err_step, identity, err_model, identity_k)
    with pytest.raises(JlawError, match="predictor_substeps is a phase-1b predictor"):
        RecipeConfig(predictor_substeps=True, predictor_minutes=0.0).validate()
    with pytest.raises(JlawError, match="substep_depth"):
        RecipeConfig(substep_depth=-1).validate()
    again = raw_step_predictor(pred, d["action"], cfg)  # from the substep predictor just made: its raw step's shape
    assert again.config() == {
        **step0.config(),
        "action_mean": again.config()["action_mean"],
        "action_std": again.config()["action_std"],
    }
    assert all(torch.equal(a, b) for a, b in zip(again.state_dict().values(), step0.state_dict().values()))
    mlp = build_predictor({"kind": "mlp", "latent_dim": 6, "action_dim": 2 * k})
    with pytest.raises(JlawError, match="needs the resmlp predictor"):
        raw_step_predictor(mlp, d["action"], cfg)
    with pytest.raises(JlawError, match="needs the resmlp predictor"):
        raw_step_predictor(
            SubstepPredictor(build_predictor({"kind": "mlp", "latent_dim": 6, "action_dim": 2}), k),
            d["action"],
            cfg,
        )


def test_bad_settings_are_named():
    with pytest.raises(JlawError, match="exactly one"):
        RecipeConfig(minutes=1.0, steps=5).validate()
    with pytest.raises(JlawError, match="seg_len"):
        RecipeConfig(seg_len=3, rollout=4).validate()
    with pytest.raises(JlawError, match="sigreg_mode"):
        RecipeConfig(sigreg_mode="sometimes").validate()
    d = moving_squares(n_episodes=2, length=8, size=32, seed=0)
    with pytest.raises(JlawError, match="long enough"):
        Segments(d["pixels"], d["action"], d["ep_len"], 5, 5)
    with pytest.raises(JlawError, match="state column"):
        Segments(d["pixels"], d["action"], d["ep_len"], 2, 1, push_weight=3.0)


def _phase_1b_run(d, z, **settings):
    """One tiny phase 1b (a fresh raw-step predictor, the recipe's default) on frozen latents ``z``."""
    from types import SimpleNamespace

    from jlaw_gtsam.training.recipe import fit_predictor

    pred = build_predictor({"kind": "resmlp", "latent_dim": z.shape[1], "action_dim": 4, **TINY_PREDICTOR})
    holder = SimpleNamespace(predictor=pred)
    seg = Segments(d["pixels"], d["action"], d["ep_len"], 3, 2)
    cfg = RecipeConfig(
        minutes=None, steps=1, frameskip=2, seg_len=3, rollout=2, predictor_segments=8, warmup=5, log_every=5
    )
    info = fit_predictor(holder, seg, z, replace(cfg, **settings), progress=False)
    return holder.predictor, info


def test_phase_1b_step_budget_is_exact_and_reproducible_and_the_predictor_comes_back_on_the_cpu():
    """``predictor_steps``: exactly that many steps with the cosine run to its end (a CPU budget gives a step count
    that follows the machine's load), and two runs with one seed give the same weights bit for bit; the
    predictor is on the CPU afterwards, where the factor graph runs it, and a CUDA device that torch does not see
    is refused before any work."""
    d = moving_squares(n_episodes=6, length=LENGTH, size=32, square=8, max_step=3.0, seed=5)
    z = np.cumsum(np.random.default_rng(1).normal(size=(len(d["pixels"]), 6)), 0).astype(np.float32)
    a, info = _phase_1b_run(d, z, predictor_steps=23, device="cpu")
    b, again = _phase_1b_run(d, z, predictor_steps=23)
    assert info["steps"] == again["steps"] == 23 and info["device"] == "cpu"
    assert [row["step"] for row in info["curve"]] == [5, 10, 15, 20, 23]  # every log_every, and the last step
    lr = RecipeConfig().predictor_lr
    assert info["curve"][-1]["lr"] == pytest.approx(lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * 22 / 23))))
    assert info["train_wall_seconds"] > 0 and info["cpu_seconds"] > 0
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert all(p.device.type == "cpu" for p in a.parameters())
    c, _ = _phase_1b_run(d, z, predictor_steps=23, seed=1)  # the seed does reach the run
    assert not torch.equal(c.state_dict()["step.inp.weight"], sa["step.inp.weight"])
    with pytest.raises(JlawError, match="not both"):
        RecipeConfig(predictor_minutes=1.0, predictor_steps=3).validate()
    with pytest.raises(JlawError, match="predictor_steps must be None or an integer >= 1"):
        RecipeConfig(predictor_steps=0).validate()
    resolved = RecipeConfig(predictor_steps=3).validate()
    assert resolved.validate() == resolved and resolved.runs_phase_1b and resolved.predictor_substeps
    if not torch.cuda.is_available():
        with pytest.raises(JlawError, match="torch sees no CUDA device"):
            RecipeConfig(device="cuda").validate()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (not in CI)")
def test_phase_1b_on_a_gpu_matches_the_cpu_run():
    """The GPU route: the same steps on CUDA give a CPU predictor whose first losses agree with the CPU run's
    (same batches; float32 kernels differ in the last digits) and which predicts alike."""
    d = moving_squares(n_episodes=6, length=LENGTH, size=32, square=8, max_step=3.0, seed=5)
    z = np.cumsum(np.random.default_rng(1).normal(size=(len(d["pixels"]), 6)), 0).astype(np.float32)
    cpu, ci = _phase_1b_run(d, z, predictor_steps=10)
    gpu, gi = _phase_1b_run(d, z, predictor_steps=10, device="cuda")
    assert gi["device"].startswith("cuda") and all(p.device.type == "cpu" for p in gpu.parameters())
    assert gi["curve"][0]["pred"] == pytest.approx(ci["curve"][0]["pred"], rel=1e-4)
    zt, at = torch.from_numpy(z[:50]), torch.zeros(50, 4)
    with torch.no_grad():
        assert torch.allclose(cpu(zt, at), gpu(zt, at), atol=1e-3)


def test_phase_1b_in_bf16_runs_under_autocast_learns_and_leaves_a_float32_predictor(monkeypatch):
    """``predictor_precision="bf16"``: the rollouts' matrix products are bfloat16 (seen from inside the step through
    ``extra_loss``), the run learns the raw step as the float32 run does (both beat the identity on every raw
    transition, scored in float32), its first losses agree with the float32 run's on the same batches, the
    predictor comes back in float32, and a CPU without native bfloat16 is warned about."""
    import jlaw_gtsam.training.recipe as recipe
    from jlaw_gtsam.cli import build_parser
    from jlaw_gtsam.commands.train import _recipe_config

    k = 2
    d = moving_squares(n_episodes=12, length=LENGTH, size=32, square=8, max_step=3.0, seed=5)
    z = (d["proprio"].astype(np.float64) @ np.random.default_rng(2).normal(size=(2, 6)) / 10.0).astype(np.float32)
    seg = Segments(d["pixels"], d["action"], d["ep_len"], 4, k)
    cfg = RecipeConfig(
        minutes=None, steps=1, frameskip=k, seg_len=4, rollout=3, predictor_steps=150, predictor_segments=16,
        substep_hidden=24, log_every=5, warmup=5, predictor_lr=3e-3,
    )  # fmt: skip
    zz, aa = torch.from_numpy(z), torch.from_numpy(d["action"]).float()
    ok = np.concatenate([np.arange(e * LENGTH, (e + 1) * LENGTH - 1) for e in range(12)])
    identity = float(((zz[ok] - zz[ok + 1]) ** 2).mean())
    runs, seen, said = {}, {}, []
    for precision in PRECISIONS:

        def probe(p, emb, act, rng, precision=precision):  # called inside the step's precision context
            seen[precision] = p.inp(torch.zeros(1, p.inp.in_features)).dtype
            return emb.new_zeros(())

        model = build_world_model(
            2, encoder={"kind": "keypoint", **TINY_ENCODER}, predictor={"kind": "resmlp", **TINY_PREDICTOR}, frameskip=k
        )
        model.predictor = build_predictor({"kind": "resmlp", "latent_dim": 6, "action_dim": 2 * k, "hidden": 8})
        info = recipe.fit_predictor(
            model,
            seg,
            z,
            replace(cfg, predictor_precision=precision),
            progress=False,
            say=said.append,
            extra_loss=probe,
        )
        step = model.predictor.step
        assert info["precision"] == precision and all(p.dtype == torch.float32 for p in step.parameters())
        with torch.no_grad():
            err = float(((step(zz[ok], aa[ok]) - zz[ok + 1]) ** 2).mean())
        assert err < 0.5 * identity, (precision, err, identity)
        runs[precision] = info
    assert seen == {"fp32": torch.float32, "bf16": torch.bfloat16}
    first = [runs[p]["curve"][0]["pred"] for p in PRECISIONS]
    assert first[1] == pytest.approx(first[0], rel=0.02) and first[1] != first[0]  # the same batches, rounded
    assert any("(12 raw-step rollouts, bf16)" in m for m in said)  # the run's summary names it (2 x 3 x 2)
    if recipe.native_bf16(torch.device("cpu")):
        assert not any("no native bfloat16" in m for m in said)
    monkeypatch.setattr(recipe, "native_bf16", lambda device: False)
    said.clear()
    recipe.fit_predictor(
        model, seg, z, replace(cfg, predictor_steps=1, predictor_precision="bf16"), progress=False, say=said.append
    )
    assert any("no native bfloat16" in m for m in said)
    with pytest.raises(JlawError, match="predictor_precision must be one of fp32, bf16"):
        RecipeConfig(predictor_precision="fp16").validate()
    args = build_parser().parse_args(["train", "pusht", "r.h5", "-o", "ck", "--predictor-precision", "bf16"])
    assert _recipe_config(args).predictor_precision == "bf16"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "pusht", "r.h5", "-o", "ck", "--predictor-precision", "fp16"])
