"""Models: encoders, predictors (Jacobians under vmap(jvp)), SIGReg, JEPA training and the decoder fit."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.squares import moving_squares
from jlaw_gtsam.factors.evaluation import predict_latents
from jlaw_gtsam.models.encoder import IMAGENET_MEAN, build_encoder, encode
from jlaw_gtsam.models.predictor import (
    MLPPredictor,
    SingleStepPredictor,
    TransformerPredictor,
    build_predictor,
    lewm_predictor_config,
    transition_network,
)
from jlaw_gtsam.models.sigreg import quadrature, random_directions, sigreg
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.training.decoder import train_decoder
from jlaw_gtsam.training.jepa import TrainConfig, evaluate_jepa, train_jepa

DT = torch.float64
TINY_CNN = dict(kind="cnn", image_size=32, latent_dim=16, channels=[8, 16, 32], projector_hidden=64)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny networks run fastest on one thread, and much faster on a busy 2-core machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def randomize_(module: torch.nn.Module, seed: int, scale: float = 0.3):
    """Every parameter and BatchNorm statistic random (zero-initialised layers would hide mistakes)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * scale)
        for name, b in module.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=g, dtype=b.dtype) * 0.3)
            elif name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=g, dtype=b.dtype) + 0.5)
    return module


# ---------------------------------------------------------------------------
# Encoders


@pytest.mark.parametrize("size", [96, 224, 32])
def test_cnn_encoder_takes_any_resolution(size):
    enc = build_encoder().eval()
    assert enc.image_size == 64 and enc.latent_dim == 64
    x = torch.randint(0, 256, (3, size, size, 3), dtype=torch.uint8)
    z = enc(x)
    assert z.shape == (3, 64) and torch.all(torch.isfinite(z))


def test_uint8_channels_last_and_float_channels_first_agree():
    enc = build_encoder(TINY_CNN).eval()
    x = torch.randint(0, 256, (4, 48, 48, 3), dtype=torch.uint8)
    xf = x.permute(0, 3, 1, 2).float() / 255.0
    with torch.no_grad():
        np.testing.assert_allclose(enc(x).numpy(), enc(xf).numpy(), atol=1e-5)
        np.testing.assert_allclose(enc(x.numpy()).numpy(), enc(x).numpy(), atol=0)
    # different images give different embeddings
    with torch.no_grad():
        assert (enc(x[:2]) - enc(x[2:])).abs().max() > 1e-3


def test_normalisation_is_inside_the_model():
    enc = build_encoder(TINY_CNN).eval()
    mean_img = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1).expand(2, 3, 32, 32)
    assert enc.preprocess(mean_img).abs().max() < 1e-6
    white = torch.ones(1, 3, 32, 32)
    assert enc.preprocess(white).min() > 2.0  # (1 - 0.485) / 0.229 = 2.25 ...


@pytest.mark.parametrize("bad", [(2, 32, 32), (2, 32, 32, 4), (2, 4, 32, 32)])
def test_encoder_rejects_bad_pixel_shapes(bad):
    enc = build_encoder(TINY_CNN)
    with pytest.raises(JlawError, match="pixels"):
        enc(torch.zeros(bad, dtype=torch.uint8))


def test_vit_encoder_default_is_lewm_sized():
    enc = build_encoder(kind="vit").eval()
    cfg = enc.config()
    assert (cfg["image_size"], cfg["patch_size"], cfg["width"], cfg["depth"], cfg["heads"]) == (224, 14, 192, 12, 3)
    assert cfg["latent_dim"] == 192 and cfg["projector_hidden"] == 2048
    assert isinstance(enc.projector.bn, torch.nn.BatchNorm1d)
    assert enc.pos_embed.shape == (1, 16 * 16 + 1, 192)
    with torch.no_grad():
        z = enc(torch.randint(0, 256, (1, 96, 96, 3), dtype=torch.uint8))  # PushT frames are 96 px
    assert z.shape == (1, 192)


def test_encode_helper_returns_numpy_and_restores_mode():
    enc = build_encoder(TINY_CNN).train()
    x = np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    z = encode(enc, x, batch_size=2)
    assert z.shape == (5, 16) and z.dtype == np.float64 and enc.training
    enc.eval()
    with torch.no_grad():
        np.testing.assert_allclose(z, enc(torch.from_numpy(x)).double().numpy(), atol=1e-6)


def test_unknown_encoder_config_key_is_named():
    with pytest.raises(JlawError, match="widht"):
        build_encoder(kind="vit", widht=3)
    with pytest.raises(JlawError, match="kind"):
        build_encoder(kind="resnet")


# ---------------------------------------------------------------------------
# Predictors


def _mlp(seed=0):
    torch.manual_seed(seed)
    p = MLPPredictor(6, 3, hidden=16, depth=2, action_mean=[0.5, -1.0, 2.0], action_std=[2.0, 0.5, 1.5])
    return randomize_(p, seed).to(DT).eval()


def _transformer(seed=0, history=3):
    torch.manual_seed(seed)
    p = TransformerPredictor(
        8,
        4,
        history=history,
        depth=2,
        heads=2,
        dim_head=4,
        mlp_dim=16,
        out_projector_hidden=12,
        action_mean=[0.1] * 4,
        action_std=[2.0] * 4,
    )
    return randomize_(p, seed).to(DT).eval()


def test_mlp_predictor_starts_as_identity():
    p = MLPPredictor(5, 2)
    z, a = torch.randn(4, 5), torch.randn(4, 2)
    assert torch.equal(p(z, a), z)


def _jac_vmap_jvp(net, z, a):
    D = z.shape[1]
    dirs = torch.eye(D, dtype=z.dtype)[:, None, :].expand(D, z.shape[0], D)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch's own jit notice on first forward-mode use
        cols = torch.func.vmap(lambda v: torch.func.jvp(lambda zz: net(zz, a), (z,), (v,))[1])(dirs)  # (D, B, D)
    return cols.permute(1, 2, 0)  # (B, out, in)


def _jac_autograd(net, z, a):
    return torch.stack(
        [torch.autograd.functional.jacobian(lambda zz: net(zz[None], a[i : i + 1])[0], z[i]) for i in range(z.shape[0])]
    )


@pytest.mark.parametrize("which", ["mlp", "transformer"])
def test_vmap_jvp_jacobian_matches_autograd(which):
    net = _mlp(1) if which == "mlp" else transition_network(_transformer(2))
    D = 6 if which == "mlp" else 8
    A = 3 if which == "mlp" else 4
    g = torch.Generator().manual_seed(3)
    z = torch.randn(5, D, generator=g, dtype=DT)
    a = torch.randn(5, A, generator=g, dtype=DT)
    J1 = _jac_vmap_jvp(net, z, a)  # no fallback: must trace under vmap(jvp)
    J2 = _jac_autograd(net, z, a)
    assert J1.shape == (5, D, D)
    np.testing.assert_allclose(J1.detach().numpy(), J2.numpy(), rtol=1e-9, atol=1e-10)
    assert (J1 - torch.eye(D, dtype=DT)).abs().max() > 1e-2  # not trivially the identity
    # and the factor graph's own batched path gives the same Jacobian
    out, J = predict_latents(net, z.numpy(), a.numpy(), jacobian=True)
    np.testing.assert_allclose(J, J2.numpy(), rtol=1e-9, atol=1e-10)
    with torch.no_grad():
        np.testing.assert_allclose(out, net(z, a).numpy(), atol=1e-12)


def test_actions_are_z_scored_inside():
    p = _mlp(4)
    raw = p.config()
    q = MLPPredictor(6, 3, hidden=16, depth=2).to(DT).eval()
    q.load_state_dict(p.state_dict())
    z, a = torch.randn(3, 6, dtype=DT), torch.randn(3, 3, dtype=DT)
    mean, std = torch.tensor(raw["action_mean"], dtype=DT), torch.tensor(raw["action_std"], dtype=DT)
    torch.testing.assert_close(p(z, a), q(z, (a - mean) / std))
    assert "action_mean" not in p.state_dict() and not any("mean" in k for k in p.state_dict())


def test_transformer_is_causal_and_action_conditioned():
    p = _transformer(5)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2, 3, 8, generator=g, dtype=DT)
    a = torch.randn(2, 3, 4, generator=g, dtype=DT)
    out = p(z, a)
    assert out.shape == (2, 3, 8)
    z2, a2 = z.clone(), a.clone()
    z2[:, 2] += 1.0
    a2[:, 2] += 1.0
    out2 = p(z2, a2)
    torch.testing.assert_close(out2[:, :2], out[:, :2])  # the future does not leak backwards
    assert (out2[:, 2] - out[:, 2]).abs().max() > 1e-3
    a3 = a.clone()
    a3[:, 0] += 1.0
    assert (p(z, a3)[:, 0] - out[:, 0]).abs().max() > 1e-3  # AdaLN injects the action
    # the single-step adapter is the first position of any longer window
    step = SingleStepPredictor(p)
    torch.testing.assert_close(step(z[:, 0], a[:, 0]), out[:, 0])
    with pytest.raises(JlawError, match="history"):
        p(torch.zeros(1, 4, 8, dtype=DT), torch.zeros(1, 4, 4, dtype=DT))


def test_adaln_zero_blocks_start_as_identity():
    torch.manual_seed(0)
    p = TransformerPredictor(8, 4, history=2, depth=2, heads=2, dim_head=4, mlp_dim=16, out_projector_hidden=0).eval()
    z = torch.randn(3, 2, 8)
    a1, a2 = torch.randn(3, 2, 4), torch.randn(3, 2, 4)
    torch.testing.assert_close(p(z, a1), p(z, a2))  # zero modulation: actions have no effect yet
    ln = torch.nn.functional.layer_norm(z + p.pos_embed, (8,), p.norm.weight, p.norm.bias)
    torch.testing.assert_close(p(z, a1), ln)


def test_lewm_predictor_config_builds_lewm_sizes():
    p = build_predictor(lewm_predictor_config())
    cfg = p.config()
    assert (cfg["history"], cfg["depth"], cfg["heads"], cfg["dim_head"], cfg["action_dim"]) == (3, 6, 16, 64, 10)
    assert len(p.blocks) == 6 and p.blocks[0].attn.qkv.weight.shape == (3 * 16 * 64, 192)
    with pytest.raises(JlawError, match="latent_dim"):
        build_predictor(kind="mlp", action_dim=2)


# ---------------------------------------------------------------------------
# SIGReg


def test_quadrature_weights_integrate_the_gaussian_window():
    t, target, w = quadrature(17, 3.0, DT)
    assert t.shape == (17,) and float(t[-1]) == 3.0
    # sum w = integral_{-3}^{3} exp(-t^2/2) dt = sqrt(2 pi) erf(3 / sqrt 2)
    from math import erf, pi, sqrt

    assert abs(float(w.sum()) - sqrt(2 * pi) * erf(3 / sqrt(2))) < 5e-3


def test_sigreg_small_for_gaussian_large_for_collapse():
    g = torch.Generator().manual_seed(0)
    N, D = 512, 32
    gauss = torch.stack([sigreg(torch.randn(N, D, generator=g), 256, generator=g) for _ in range(4)]).mean()
    assert 0.7 < float(gauss) < 1.5  # E = integral (1 - e^{-t^2}) e^{-t^2/2} ~ 1.05, independent of N
    same = sigreg(torch.full((N, D), 0.3), 256, generator=g)
    rank1 = sigreg(torch.randn(N, 1, generator=g) * torch.randn(1, D, generator=g), 256, generator=g)
    wide = sigreg(3.0 * torch.randn(N, D, generator=g), 256, generator=g)
    shifted = sigreg(torch.randn(N, D, generator=g) + 1.0, 256, generator=g)
    for name, v in [("all equal", same), ("rank-1", rank1), ("std 3", wide), ("mean 1", shifted)]:
        assert float(v) > 20 * float(gauss), (name, float(v))
    # collapse grows with the batch, the Gaussian value does not
    assert float(sigreg(torch.zeros(2 * N, D), 64, generator=g)) > 1.8 * float(
        sigreg(torch.zeros(N, D), 64, generator=g)
    )


def test_sigreg_leading_axes_are_tested_separately():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(3, 64, 8, generator=g)
    z[1] *= 0.0
    dirs = random_directions(8, 50, torch.Generator().manual_seed(2))
    each = [sigreg(z[i], directions=dirs) for i in range(3)]
    torch.testing.assert_close(sigreg(z, directions=dirs), torch.stack(each).mean())


def test_sigreg_gradients_flow_and_undo_collapse():
    g = torch.Generator().manual_seed(0)
    z = (0.05 * torch.randn(256, 8, generator=g)).requires_grad_(True)
    opt = torch.optim.Adam([z], lr=0.05)
    first = None
    for _ in range(60):
        loss = sigreg(z, 64, generator=g)
        opt.zero_grad()
        loss.backward()
        assert torch.all(torch.isfinite(z.grad)) and z.grad.abs().max() > 0
        first = first if first is not None else float(loss.detach())
        opt.step()
    assert float(loss.detach()) < 0.2 * first
    assert float(z.detach().std(0).mean()) > 0.3


def test_sigreg_rejects_bad_input():
    with pytest.raises(JlawError):
        sigreg(torch.zeros(5))
    with pytest.raises(JlawError, match="at least 2"):
        sigreg(torch.zeros(1, 4))


# ---------------------------------------------------------------------------
# JEPA training


@pytest.fixture(scope="module")
def squares():
    return moving_squares(n_episodes=48, length=12, size=32, square=8, max_step=3.0, seed=0)


@pytest.fixture(scope="module")
def trained(squares):
    model = build_world_model(2, encoder=TINY_CNN, predictor=dict(hidden=64), seed=0)
    res = train_jepa(
        model,
        squares["pixels"],
        squares["action"],
        squares["ep_len"],
        steps=300,
        batch_size=32,
        lr=2e-3,
        num_projections=128,
        eval_every=150,
        log_every=50,
        val_fraction=0.2,
        progress=False,
        device="auto",
    )
    return model, res


def test_jepa_training_does_not_collapse_and_beats_identity(trained, squares):
    model, res = trained
    f = res.final
    assert f["val_emb_std"] > 0.3, f  # embeddings did not collapse
    assert f["val_pred_mse"] < 0.7 * f["val_identity_mse"], f  # the action carries information
    assert f["val_transition_mse"] == pytest.approx(f["val_pred_mse"])  # history 1: the graph's P is the same
    h = res.history
    assert h["step"] == [50, 100, 150, 200, 250, 300] and len(h["loss"]) == 6
    assert h["val_step"] == [150, 300]
    assert h["sigreg"][-1] < h["sigreg"][0]
    assert all(np.isfinite(h["loss"]))
    # z-scoring statistics of the training actions are kept in the predictor's config
    cfg = model.predictor.config()
    assert np.allclose(cfg["action_std"], squares["action"].std(0), rtol=0.2)
    assert not model.training


def test_collapsed_encoder_fails_the_checks(squares):
    """The assertions above can fail: a constant encoder has no spread and does not beat identity."""
    model = build_world_model(2, encoder=TINY_CNN, predictor=dict(hidden=64), seed=0)
    with torch.no_grad():
        for p in model.encoder.parameters():
            p.zero_()
    m = evaluate_jepa(model, squares["pixels"][:120], squares["action"][:120], squares["ep_len"][:10])
    assert m["emb_std"] < 1e-6 and not m["pred_mse"] < 0.7 * m["identity_mse"]


def test_training_accepts_windows_and_batches(squares):
    model = build_world_model(
        2,
        encoder=TINY_CNN,
        predictor={
            "kind": "transformer",
            "history": 2,
            "depth": 1,
            "heads": 2,
            "dim_head": 8,
            "mlp_dim": 32,
            "out_projector_hidden": 0,
        },
        seed=1,
    )
    L = 6
    pix = squares["pixels"][: 20 * L].reshape(20, L, 32, 32, 3)
    act = squares["action"][: 20 * L].reshape(20, L, 2)[:, :-1]
    res = train_jepa(
        model,
        pix,
        act,
        steps=3,
        batch_size=4,
        num_projections=16,
        progress=False,
        log_every=1,
        eval_every=3,
        stop_grad_target=True,
    )
    assert res.history["step"] == [1, 2, 3] and "val_pred_mse" in res.final
    assert model.transition()(torch.zeros(2, 16), torch.zeros(2, 2)).shape == (2, 16)

    def batches():
        rng = np.random.default_rng(0)
        for _ in range(4):
            idx = rng.integers(0, 20, size=4)
            yield {"pixels": pix[idx, :3], "action": act[idx, :2]}

    res2 = train_jepa(model, batches=batches(), steps=10, batch_size=4, num_projections=16, progress=False, log_every=2)
    assert res2.final["steps"] == 4  # the iterator ran out first
    assert res2.history["step"] == [2, 4]


def test_windows_objects_are_taken_as_already_skipped(squares):
    """Windows as the data layer cuts them: frames k apart, k raw actions concatenated per step."""
    from types import SimpleNamespace

    model = build_world_model(2, encoder=TINY_CNN, frameskip=2, seed=0)
    W, L, k = 10, 4, 2
    rows = np.arange(W)[:, None] * 12 + k * np.arange(L)[None]  # one window per episode of the fixture
    pix = squares["pixels"][rows]
    act = squares["action"][rows[:, :, None] + np.arange(k)].reshape(W, L, k * 2)
    res = train_jepa(
        model,
        windows=SimpleNamespace(pixels=pix, actions=act),
        steps=2,
        batch_size=4,
        num_projections=8,
        progress=False,
        log_every=1,
    )
    assert len(res.history["loss"]) == 2
    np.testing.assert_allclose(model.predictor.config()["action_mean"], act[:, :-1].reshape(-1, 4).mean(0), atol=0.5)
    m = evaluate_jepa(model, windows={"pixels": pix, "actions": act})
    assert m["windows"] == W * (L - 1)
    with pytest.raises(JlawError, match="window actions have 2 dims"):
        train_jepa(model, windows=(pix, act[..., :2]), steps=1, progress=False)


def test_training_frameskip_concatenates_actions(squares):
    model = build_world_model(2, encoder=TINY_CNN, frameskip=3, seed=0)
    assert model.action_dim == 6
    res = train_jepa(
        model,
        squares["pixels"][:240],
        squares["action"][:240],
        squares["ep_len"][:20],
        steps=2,
        batch_size=4,
        num_projections=8,
        progress=False,
        log_every=1,
    )
    assert len(res.history["loss"]) == 2
    std = np.asarray(model.predictor.config()["action_std"])
    assert std.shape == (6,) and np.allclose(std[:2], std[2:4])


def test_training_input_errors(squares):
    model = build_world_model(3, encoder=TINY_CNN)
    with pytest.raises(JlawError, match="actions have 2 dims"):
        train_jepa(model, squares["pixels"][:24], squares["action"][:24], steps=1, progress=False)
    model = build_world_model(2, encoder=TINY_CNN, frameskip=20)
    with pytest.raises(JlawError, match="shorter than"):
        train_jepa(
            model, squares["pixels"][:24], squares["action"][:24], [12, 12], steps=1, progress=False, val_fraction=0
        )
    with pytest.raises(JlawError, match="sum to"):
        train_jepa(model, squares["pixels"][:24], squares["action"][:24], [12, 11], steps=1, progress=False)
    with pytest.raises(JlawError, match="unknown training option"):
        train_jepa(model, squares["pixels"][:24], squares["action"][:24], stepz=1)
    if not torch.cuda.is_available():
        with pytest.raises(JlawError, match="CUDA"):
            train_jepa(model, squares["pixels"][:24], squares["action"][:24], steps=1, device="cuda")


def test_lewm_train_config():
    cfg = TrainConfig.lewm()
    assert (cfg.lr, cfg.batch_size, cfg.sigreg_weight, cfg.num_projections, cfg.knots) == (5e-5, 128, 0.09, 1024, 17)


# ---------------------------------------------------------------------------
# Phase 2


def test_train_decoder_fits_frozen_embeddings(trained, squares):
    model, _ = trained
    before = {k: v.clone() for k, v in model.encoder.state_dict().items()}
    res = train_decoder(
        model.encoder, squares["proprio"], squares["pixels"], steps=300, batch_size=128, lr=3e-3, progress=False
    )
    for k, v in model.encoder.state_dict().items():
        assert torch.equal(v, before[k]), f"encoder tensor {k} changed"
    f = res.final
    assert f["val_mse"] < 0.6 * f["target_var"], f  # the square's position explains most of the embedding
    dec = res.model
    assert dec(torch.zeros(3, 2)).shape == (3, 16)
    cfg = dec.config()
    np.testing.assert_allclose(cfg["input_mean"], squares["proprio"].mean(0), rtol=0.1)
    # the same with precomputed targets and a mask
    z = encode(model.encoder, squares["pixels"])
    mask = np.zeros(len(z), bool)
    mask[:200] = True
    res2 = train_decoder(None, squares["proprio"], targets=z, mask=mask, steps=5, progress=False)
    assert len(res2.history["train_mse"]) == 1
    with pytest.raises(JlawError, match="images but"):
        train_decoder(model.encoder, squares["proprio"][:5], squares["pixels"][:6], steps=1, progress=False)


def test_train_decoder_takes_any_decoder_network(trained, squares):
    """E.g. the pose decoder h(T) of the coupling factor, fitted on (N, 4, 4) pose matrices."""
    from jlaw_gtsam.models.networks import PoseDecoder

    model, _ = trained
    n = 120
    T = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    T[:, :2, 3] = squares["proprio"][:n] / 32.0
    res = train_decoder(
        model.encoder,
        T,
        squares["pixels"][:n],
        decoder=PoseDecoder(16, hidden=16),
        steps=40,
        log_every=10,
        progress=False,
    )
    assert res.model(torch.from_numpy(T[:3])).shape == (3, 16)
    assert res.history["train_mse"][-1] < res.history["train_mse"][0]
