"""Checkpoints (safetensors, never unpickled, checked against the config, atomic) and the LeWM layout loader."""

from __future__ import annotations

import errno
import json
import math
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models import checkpoint as ckpt
from jlaw_gtsam.models.checkpoint import load_checkpoint, load_world_model, safe_torch_load, save_checkpoint
from jlaw_gtsam.models.encoder import IMAGENET_MEAN, IMAGENET_STD
from jlaw_gtsam.models.lewm import (
    export_lewm,
    is_lewm_checkpoint,
    load_lewm,
    resolve_lewm_weights,
    transformers5_name,
    translate_name,
)
from jlaw_gtsam.models.predictor import build_decoder
from jlaw_gtsam.models.world_model import build_world_model

TINY_CNN = dict(kind="cnn", image_size=32, latent_dim=16, channels=[8, 16], projector_hidden=32)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _perturb(module, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.1)
        for name, b in module.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=g) * 0.2)
            elif name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=g) + 0.5)
    return module


def _model(seed=0):
    m = build_world_model(2, encoder=TINY_CNN, predictor=dict(hidden=16), frameskip=2, seed=seed)
    m.predictor.set_action_stats([0.5, -1.0, 0.5, -1.0], [2.0, 3.0, 2.0, 3.0])
    return _perturb(m, seed).eval()


def _pixels(n=3, size=40, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8))


# ---------------------------------------------------------------------------
# Round trip


def test_round_trip_world_model_and_decoder(tmp_path):
    m = _model()
    dec = build_decoder(input_dim=3, latent_dim=16, hidden=8, input_mean=[1, 2, 3], input_std=[4, 5, 6]).double()
    path = save_checkpoint(
        tmp_path / "ck",
        {"encoder": m.encoder, "predictor": m.predictor, "decoder": dec},
        meta={"note": "test", "epochs": 3},
    )
    assert sorted(os.listdir(path)) == ["config.json", "weights.safetensors"]
    cfg = json.loads((path / "config.json").read_text())
    assert cfg["components"]["predictor"]["action_std"] == [2.0, 3.0, 2.0, 3.0]  # normalisation in the config
    assert cfg["components"]["decoder"]["input_mean"] == [1.0, 2.0, 3.0]
    c = load_checkpoint(path)
    assert c.meta == {"note": "test", "epochs": 3}
    x = _pixels()
    z, a = torch.randn(4, 16), torch.randn(4, 4)
    with torch.no_grad():
        torch.testing.assert_close(c.encoder(x), m.encoder(x), rtol=0, atol=0)
        torch.testing.assert_close(c.predictor(z, a), m.predictor(z, a), rtol=0, atol=0)
        s = torch.randn(5, 3, dtype=torch.float64)
        assert c.decoder.net[0].weight.dtype == torch.float64  # dtype kept
        torch.testing.assert_close(c.decoder(s), dec(s), rtol=0, atol=0)
    assert not c.encoder.training


def test_world_model_checkpoint_keeps_frameskip(tmp_path):
    m = _model(1)
    save_checkpoint(tmp_path / "wm", m)
    tp = build_world_model(
        2,
        encoder=TINY_CNN,
        predictor={
            "kind": "transformer",
            "depth": 1,
            "heads": 2,
            "dim_head": 4,
            "mlp_dim": 8,
            "out_projector_hidden": 8,
        },
    )
    save_checkpoint(tmp_path / "step", {"predictor": tp.transition()})  # the graph adapter saves its model
    assert load_checkpoint(tmp_path / "step").predictor.config()["kind"] == "transformer"
    w = load_world_model(tmp_path / "wm")
    assert w.frameskip == 2 and w.action_dim == 4
    with torch.no_grad():
        torch.testing.assert_close(
            w.transition()(torch.ones(2, 16), torch.ones(2, 4)), m.transition()(torch.ones(2, 16), torch.ones(2, 4))
        )


# ---------------------------------------------------------------------------
# Atomic save


def test_save_replaces_a_checkpoint_atomically_and_leaves_no_temporaries(tmp_path):
    p = tmp_path / "ck"
    save_checkpoint(p, _model(0))
    save_checkpoint(p, _model(1), meta={"v": 2})
    assert load_checkpoint(p).meta == {"v": 2}
    assert sorted(os.listdir(tmp_path)) == ["ck"]
    with pytest.raises(JlawError, match="overwrite"):
        save_checkpoint(p, _model(0), overwrite=False)


def test_failed_save_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    p = tmp_path / "ck"
    save_checkpoint(p, _model(0), meta={"v": 1})
    import safetensors.torch

    def boom(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(safetensors.torch, "save_file", boom)
    with pytest.raises(JlawError, match=f"cannot write {p}: No space left on device"):  # the target, one line
        save_checkpoint(p, _model(1), meta={"v": 2})
    assert load_checkpoint(p).meta == {"v": 1}
    assert sorted(os.listdir(tmp_path)) == ["ck"]


def test_save_never_replaces_a_foreign_directory(tmp_path):
    d = tmp_path / "results"
    d.mkdir()
    (d / "precious.txt").write_text("keep me")
    with pytest.raises(JlawError, match="not a jlaw checkpoint"):
        save_checkpoint(d, _model(0))
    assert (d / "precious.txt").read_text() == "keep me"


def test_save_rejects_modules_without_config(tmp_path):
    with pytest.raises(JlawError, match="no config"):
        save_checkpoint(tmp_path / "x", {"predictor": torch.nn.Linear(2, 2)})
    with pytest.raises(JlawError, match="JSON"):
        save_checkpoint(tmp_path / "x", _model(0), meta={"bad": object()})
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------
# Config and weights checked against each other


def _edit_config(path, fn):
    cfg = json.loads((path / "config.json").read_text())
    fn(cfg)
    (path / "config.json").write_text(json.dumps(cfg))


def test_shape_mismatch_names_tensor_and_both_shapes(tmp_path):
    p = save_checkpoint(tmp_path / "ck", _model(0))

    def widen(cfg):
        cfg["components"]["predictor"]["hidden"] = 24
        cfg.pop("tensors")

    _edit_config(p, widen)
    with pytest.raises(JlawError) as e:
        load_checkpoint(p)
    msg = str(e.value)
    assert "'predictor.body.0.weight'" in msg and "(16, 20)" in msg and "(24, 20)" in msg, msg
    assert "\n" not in msg


def test_missing_and_unexpected_tensors_are_named(tmp_path):
    p = save_checkpoint(tmp_path / "ck", _model(0))
    tensors = load_file(str(p / "weights.safetensors"))
    del tensors["predictor.head.bias"]
    tensors["predictor.extra"] = torch.zeros(3)
    save_file(tensors, str(p / "weights.safetensors"))
    with pytest.raises(JlawError) as e:
        load_checkpoint(p)
    assert "'predictor.head.bias'" in str(e.value) and "'predictor.extra'" in str(e.value)


def test_bad_configs_are_reported(tmp_path):
    p = save_checkpoint(tmp_path / "ck", _model(0))
    _edit_config(p, lambda c: c["components"]["encoder"].update(colour="blue"))
    with pytest.raises(JlawError, match="colour"):
        load_checkpoint(p)
    _edit_config(p, lambda c: c["components"]["encoder"].update(kind="resnet"))
    with pytest.raises(JlawError, match="resnet"):
        load_checkpoint(p)
    (p / "config.json").write_text("{not json")
    with pytest.raises(JlawError, match="not valid JSON"):
        load_checkpoint(p)
    with pytest.raises(JlawError, match="no checkpoint directory"):
        load_checkpoint(tmp_path / "nowhere")


# ---------------------------------------------------------------------------
# Never unpickle


class _Payload:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def _payload_is_live(tmp_path):
    """The crafted pickle really runs code when unpickled (so the refusals below mean something)."""
    probe = tmp_path / "probe_marker"
    data = pickle.dumps(_Payload(probe))
    subprocess.run(
        [sys.executable, "-c", "import pickle, sys; pickle.loads(sys.stdin.buffer.read())"], input=data, check=True
    )
    assert probe.exists()


def test_pickle_posing_as_safetensors_is_refused_unrun(tmp_path):
    _payload_is_live(tmp_path)
    p = save_checkpoint(tmp_path / "ck", _model(0))
    marker = tmp_path / "marker"
    (p / "weights.safetensors").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(JlawError, match="refusing.*pickle"):
        load_checkpoint(p)
    assert not marker.exists()
    # a torch.save zip in its place: refused too
    torch.save({"x": _Payload(marker)}, p / "weights.safetensors")
    with pytest.raises(JlawError, match="refusing.*zip"):
        load_checkpoint(p)
    assert not marker.exists()


def test_safe_torch_load_refuses_code_and_reads_tensors(tmp_path):
    marker = tmp_path / "marker"
    torch.save({"w": torch.ones(2), "evil": _Payload(marker)}, tmp_path / "evil.pt")
    with pytest.raises(JlawError, match="refusing"):
        safe_torch_load(tmp_path / "evil.pt")
    (tmp_path / "raw.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(JlawError):
        safe_torch_load(tmp_path / "raw.pkl")
    assert not marker.exists()
    torch.save({"w": torch.arange(3.0)}, tmp_path / "ok.pt")
    assert torch.equal(safe_torch_load(tmp_path / "ok.pt")["w"], torch.arange(3.0))


def test_lewm_loader_refuses_pickled_code(tmp_path):
    marker = tmp_path / "marker"
    d = tmp_path / "release"
    d.mkdir()
    torch.save(_Payload(marker), d / "weights.pt")
    (d / "config.json").write_text("{}")
    with pytest.raises(JlawError, match="refusing"):
        load_lewm(d)
    assert not marker.exists()


def test_load_checkpoint_never_calls_unsafe_torch_load(tmp_path, monkeypatch):
    p = save_checkpoint(tmp_path / "ck", _model(0))
    real = torch.load
    calls = []

    def spy(*a, **k):
        calls.append(k.get("weights_only"))
        return real(*a, **k)

    monkeypatch.setattr(torch, "load", spy)
    load_checkpoint(p)
    safe_torch_load(_save_tmp(tmp_path))
    assert calls and all(c is True for c in calls)


def _save_tmp(tmp_path):
    torch.save({"a": torch.zeros(1)}, tmp_path / "a.pt")
    return tmp_path / "a.pt"


# ---------------------------------------------------------------------------
# LeWM layout: a random model written with LeWM's names by this test, and an independent reference forward

ENC = dict(image=28, patch=14, width=16, depth=2, heads=2, mlp=32, proj_hidden=24, latent=12)
PRED = dict(frames=3, depth=2, heads=2, dim_head=4, mlp=20, act=6, smooth=5, scale=2, head_hidden=10)


def _lewm_state(seed=0):
    """A LeWM-named state dict, written out by hand (independently of the loader's rules)."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape, s=0.3):
        return torch.randn(*shape, generator=g) * s

    W, L, D = ENC["width"], ENC["latent"], ENC["latent"]
    n = (ENC["image"] // ENC["patch"]) ** 2
    sd = {
        "encoder.embeddings.cls_token": r(1, 1, W),
        "encoder.embeddings.position_embeddings": r(1, n + 1, W),
        "encoder.embeddings.patch_embeddings.projection.weight": r(W, 3, ENC["patch"], ENC["patch"], s=0.05),
        "encoder.embeddings.patch_embeddings.projection.bias": r(W),
        "encoder.layernorm.weight": 1 + r(W),
        "encoder.layernorm.bias": r(W),
    }
    for i in range(ENC["depth"]):
        b = f"encoder.encoder.layer.{i}."
        for part, shape in [
            ("attention.attention.query", (W, W)),
            ("attention.attention.key", (W, W)),
            ("attention.attention.value", (W, W)),
            ("attention.output.dense", (W, W)),
            ("intermediate.dense", (ENC["mlp"], W)),
            ("output.dense", (W, ENC["mlp"])),
        ]:
            sd[b + part + ".weight"] = r(*shape)
            sd[b + part + ".bias"] = r(shape[0])
        for ln in ("layernorm_before", "layernorm_after"):
            sd[b + ln + ".weight"], sd[b + ln + ".bias"] = 1 + r(W), r(W)
    for head, i, h, o in [("projector", W, ENC["proj_hidden"], L), ("pred_proj", D, PRED["head_hidden"], D)]:
        sd.update(
            {
                f"{head}.net.0.weight": r(h, i),
                f"{head}.net.0.bias": r(h),
                f"{head}.net.1.weight": 1 + r(h),
                f"{head}.net.1.bias": r(h),
                f"{head}.net.1.running_mean": r(h),
                f"{head}.net.1.running_var": 0.5 + torch.rand(h, generator=g),
                f"{head}.net.1.num_batches_tracked": torch.tensor(7),
                f"{head}.net.3.weight": r(o, h),
                f"{head}.net.3.bias": r(o),
            }
        )
    inner = PRED["heads"] * PRED["dim_head"]
    sd["predictor.pos_embedding"] = r(1, PRED["frames"], D)
    for i in range(PRED["depth"]):
        b = f"predictor.transformer.layers.{i}."
        sd.update(
            {
                b + "attn.norm.weight": 1 + r(D),
                b + "attn.norm.bias": r(D),
                b + "attn.to_qkv.weight": r(3 * inner, D),
                b + "attn.to_out.0.weight": r(D, inner),
                b + "attn.to_out.0.bias": r(D),
                b + "mlp.net.0.weight": 1 + r(D),
                b + "mlp.net.0.bias": r(D),
                b + "mlp.net.1.weight": r(PRED["mlp"], D),
                b + "mlp.net.1.bias": r(PRED["mlp"]),
                b + "mlp.net.4.weight": r(D, PRED["mlp"]),
                b + "mlp.net.4.bias": r(D),
                b + "adaLN_modulation.1.weight": r(6 * D, D),
                b + "adaLN_modulation.1.bias": r(6 * D),
            }
        )
    sd["predictor.transformer.norm.weight"], sd["predictor.transformer.norm.bias"] = 1 + r(D), r(D)
    sd.update(
        {
            "action_encoder.patch_embed.weight": r(PRED["smooth"], PRED["act"], 1),
            "action_encoder.patch_embed.bias": r(PRED["smooth"]),
            "action_encoder.embed.0.weight": r(PRED["scale"] * D, PRED["smooth"]),
            "action_encoder.embed.0.bias": r(PRED["scale"] * D),
            "action_encoder.embed.2.weight": r(D, PRED["scale"] * D),
            "action_encoder.embed.2.bias": r(D),
        }
    )
    return sd


def _lewm_config():
    D = ENC["latent"]
    return {
        "encoder": {
            "_target_": "stable_pretraining.backbone.utils.vit_hf",
            "size": "tiny",
            "patch_size": ENC["patch"],
            "image_size": ENC["image"],
            "hidden_size": ENC["width"],
            "num_hidden_layers": ENC["depth"],
            "num_attention_heads": ENC["heads"],
            "intermediate_size": ENC["mlp"],
        },
        "predictor": {
            "num_frames": PRED["frames"],
            "input_dim": D,
            "hidden_dim": D,
            "output_dim": D,
            "depth": PRED["depth"],
            "heads": PRED["heads"],
            "mlp_dim": PRED["mlp"],
            "dim_head": PRED["dim_head"],
            "dropout": 0.1,
            "emb_dropout": 0.0,
        },
        "action_encoder": {
            "input_dim": PRED["act"],
            "smoothed_dim": PRED["smooth"],
            "emb_dim": D,
            "mlp_scale": PRED["scale"],
        },
        "projector": {"input_dim": ENC["width"], "hidden_dim": ENC["proj_hidden"], "output_dim": D},
        "pred_proj": {"input_dim": D, "hidden_dim": PRED["head_hidden"], "output_dim": D},
    }


def _write_release(d, sd, cfg, wrap=None):
    d.mkdir(parents=True, exist_ok=True)
    torch.save(sd if wrap is None else {wrap: sd}, d / "weights.pt")
    (d / "config.json").write_text(json.dumps(cfg))
    return d


def _ref_mlp(sd, head, x):
    h = F.linear(x, sd[f"{head}.net.0.weight"], sd[f"{head}.net.0.bias"])
    h = F.batch_norm(
        h,
        sd[f"{head}.net.1.running_mean"],
        sd[f"{head}.net.1.running_var"],
        sd[f"{head}.net.1.weight"],
        sd[f"{head}.net.1.bias"],
        training=False,
        eps=1e-5,
    )
    return F.linear(F.gelu(h), sd[f"{head}.net.3.weight"], sd[f"{head}.net.3.bias"])


def _ref_encode(sd, pixels_uint8):
    """LeWM's encoder as HF ViT computes it, on pixels already at the model's size."""
    x = pixels_uint8.permute(0, 3, 1, 2).float() / 255
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    p = "encoder.embeddings."
    x = (
        F.conv2d(
            x,
            sd[p + "patch_embeddings.projection.weight"],
            sd[p + "patch_embeddings.projection.bias"],
            stride=ENC["patch"],
        )
        .flatten(2)
        .transpose(1, 2)
    )
    x = torch.cat([sd[p + "cls_token"].expand(x.shape[0], 1, -1), x], 1) + sd[p + "position_embeddings"]
    W, H = ENC["width"], ENC["heads"]
    for i in range(ENC["depth"]):
        b = f"encoder.encoder.layer.{i}."

        def lin(name, t):
            return F.linear(t, sd[b + name + ".weight"], sd[b + name + ".bias"])

        h = F.layer_norm(x, (W,), sd[b + "layernorm_before.weight"], sd[b + "layernorm_before.bias"], eps=1e-12)
        q, k, v = (
            lin(f"attention.attention.{n}", h).unflatten(-1, (H, W // H)).transpose(1, 2)
            for n in ("query", "key", "value")
        )
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(W // H), -1) @ v
        x = x + lin("attention.output.dense", att.transpose(1, 2).flatten(2))
        h = F.layer_norm(x, (W,), sd[b + "layernorm_after.weight"], sd[b + "layernorm_after.bias"], eps=1e-12)
        x = x + lin("output.dense", F.gelu(lin("intermediate.dense", h)))
    x = F.layer_norm(x, (W,), sd["encoder.layernorm.weight"], sd["encoder.layernorm.bias"], eps=1e-12)
    return _ref_mlp(sd, "projector", x[:, 0])


def _ref_predict(sd, emb, act, action_mean, action_std):
    """LeWM's ARPredictor + action Embedder + pred_proj."""
    D, H, dh = ENC["latent"], PRED["heads"], PRED["dim_head"]
    a = (act - action_mean) / action_std
    c = F.conv1d(
        a.transpose(1, 2), sd["action_encoder.patch_embed.weight"], sd["action_encoder.patch_embed.bias"]
    ).transpose(1, 2)
    c = F.linear(
        F.silu(F.linear(c, sd["action_encoder.embed.0.weight"], sd["action_encoder.embed.0.bias"])),
        sd["action_encoder.embed.2.weight"],
        sd["action_encoder.embed.2.bias"],
    )
    T = emb.shape[1]
    x = emb + sd["predictor.pos_embedding"][:, :T]
    for i in range(PRED["depth"]):
        b = f"predictor.transformer.layers.{i}."
        mod = F.linear(F.silu(c), sd[b + "adaLN_modulation.1.weight"], sd[b + "adaLN_modulation.1.bias"])
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = mod.chunk(6, -1)
        h = F.layer_norm(x, (D,), eps=1e-6) * (1 + scale_msa) + shift_msa
        h = F.layer_norm(h, (D,), sd[b + "attn.norm.weight"], sd[b + "attn.norm.bias"])
        q, k, v = (
            t.unflatten(-1, (H, dh)).transpose(1, 2) for t in F.linear(h, sd[b + "attn.to_qkv.weight"]).chunk(3, -1)
        )
        att = F.scaled_dot_product_attention(q, k, v, is_causal=True).transpose(1, 2).flatten(2)
        x = x + gate_msa * F.linear(att, sd[b + "attn.to_out.0.weight"], sd[b + "attn.to_out.0.bias"])
        h = F.layer_norm(x, (D,), eps=1e-6) * (1 + scale_mlp) + shift_mlp
        h = F.layer_norm(h, (D,), sd[b + "mlp.net.0.weight"], sd[b + "mlp.net.0.bias"])
        h = F.linear(
            F.gelu(F.linear(h, sd[b + "mlp.net.1.weight"], sd[b + "mlp.net.1.bias"])),
            sd[b + "mlp.net.4.weight"],
            sd[b + "mlp.net.4.bias"],
        )
        x = x + gate_mlp * h
    x = F.layer_norm(x, (D,), sd["predictor.transformer.norm.weight"], sd["predictor.transformer.norm.bias"])
    return _ref_mlp(sd, "pred_proj", x.reshape(-1, D)).reshape(x.shape)


@pytest.mark.parametrize("wrap", [None, "state_dict"])
def test_lewm_release_loads_and_matches_reference(tmp_path, wrap):
    sd = _lewm_state(0)
    if wrap:  # a Lightning-style wrapper with a "model." prefix
        sd = {"model." + k: v for k, v in sd.items()}
    d = _write_release(tmp_path / "release", sd, _lewm_config(), wrap)
    sd = {k.removeprefix("model."): v for k, v in sd.items()}
    mean, std = torch.linspace(-1, 1, PRED["act"]), torch.linspace(0.5, 2, PRED["act"])
    wm = load_lewm(d, action_mean=mean, action_std=std)
    assert not wm.training and wm.history == 3 and wm.latent_dim == ENC["latent"] and wm.frameskip == 1
    pix = _pixels(4, ENC["image"], seed=1)
    with torch.no_grad():
        z = wm.encoder(pix)
        torch.testing.assert_close(z, _ref_encode(sd, pix), rtol=1e-4, atol=1e-5)
        emb = torch.randn(2, 3, ENC["latent"], generator=torch.Generator().manual_seed(2))
        act = torch.randn(2, 3, PRED["act"], generator=torch.Generator().manual_seed(3)) * 2
        ref = _ref_predict(sd, emb, act, mean, std)
        torch.testing.assert_close(wm.predictor(emb, act), ref, rtol=1e-4, atol=1e-5)
        # the graph's P(z, a): history 1 = the first position of the reference
        torch.testing.assert_close(wm.transition()(emb[:, 0], act[:, 0]), ref[:, 0], rtol=1e-4, atol=1e-5)
    # export writes the same layout back (transformers-4 names, as the release), or transformers-5 names
    out = export_lewm(wm, tmp_path / "again", transformers_names="4")
    again = safe_torch_load(out / "weights.pt")
    assert set(again) == set(sd)
    for k in sd:
        assert torch.equal(again[k], sd[k]), k
    wm2 = load_lewm(out, action_mean=mean, action_std=std)
    with torch.no_grad():
        torch.testing.assert_close(wm2.encoder(pix), z)
    v5 = safe_torch_load(export_lewm(wm, tmp_path / "v5", transformers_names="5") / "weights.pt")
    assert "encoder.layers.0.attention.q_proj.weight" in v5 and not any(".attention.attention." in k for k in v5)
    assert {k: v.shape for k, v in v5.items()} == {transformers5_name(k): v.shape for k, v in sd.items()}
    with torch.no_grad():  # the export's own statistics come back without passing them
        torch.testing.assert_close(load_lewm(tmp_path / "v5").predictor(emb, act), ref, rtol=1e-4, atol=1e-5)


def test_lewm_loader_names_what_it_cannot_map(tmp_path):
    sd = _lewm_state(1)
    sd["predictor.transformer.layers.0.attn.rotary.freqs"] = torch.zeros(4)
    d = _write_release(tmp_path / "a", sd, _lewm_config())
    with pytest.raises(JlawError, match="rotary"):
        load_lewm(d)
    sd = _lewm_state(1)
    del sd["pred_proj.net.3.bias"]
    d = _write_release(tmp_path / "b", sd, _lewm_config())
    with pytest.raises(JlawError, match="predictor.out_projector.fc2.bias"):
        load_lewm(d)


def test_lewm_config_disagreeing_with_weights_names_the_tensor(tmp_path):
    cfg = _lewm_config()
    cfg["predictor"]["num_frames"] = 4
    d = _write_release(tmp_path / "a", _lewm_state(2), cfg)
    with pytest.raises(JlawError, match="num_frames = 4.*predictor.pos_embedding.*3"):
        load_lewm(d)
    cfg = _lewm_config()
    cfg["predictor"]["heads"] = 3
    d = _write_release(tmp_path / "b", _lewm_state(2), cfg)
    with pytest.raises(JlawError, match="heads = 3.*to_qkv"):
        load_lewm(d)


def test_lewm_names_for_the_renamed_vit_layout():
    assert translate_name("encoder.layers.3.attention.q_proj.weight") == "encoder.blocks.3.attn.q.weight"
    assert translate_name("encoder.encoder.layer.11.output.dense.bias") == "encoder.blocks.11.fc2.bias"
    assert translate_name("module.pred_proj.net.1.running_var") == "predictor.out_projector.bn.running_var"
    assert translate_name("encoder.pooler.dense.weight") is None
    with pytest.raises(KeyError):
        translate_name("decoder.weight")


def test_full_size_lewm_layout_round_trip(tmp_path):
    """LeWM's real sizes (ViT-tiny 224/14, 6-block predictor, 10 action inputs): ~18 M parameters, ~70 MB."""
    torch.manual_seed(0)
    wm = build_world_model(2, frameskip=5, lewm=True).eval()
    n = sum(p.numel() for p in wm.parameters())
    assert 17e6 < n < 20e6
    d = export_lewm(wm, tmp_path / "lewm")
    assert 60e6 < (d / "weights.pt").stat().st_size < 80e6
    wm2 = load_lewm(d)
    assert wm2.frameskip == 5 and wm2.action_dim == 10
    pix = _pixels(1, 96, seed=4)
    with torch.no_grad():
        torch.testing.assert_close(wm2.encoder(pix), wm.encoder(pix))
    assert ckpt.FORMAT == "jlaw-checkpoint"


def test_lewm_folder_resolution_as_the_training_callback_saves(tmp_path):
    """A folder with one weights_epoch_N.pt (LeWM's training callback) loads; several are refused naming them;
    weights.pt wins; frameskip comes from data.dataset.frameskip (the whole training config, model under
    "model")."""
    sd = _lewm_state(3)
    d = tmp_path / "run"
    d.mkdir()
    torch.save(sd, d / "weights_epoch_2.pt")
    (d / "config.json").write_text(json.dumps({"model": _lewm_config(), "data": {"dataset": {"frameskip": 2}}}))
    assert resolve_lewm_weights(d) == d / "weights_epoch_2.pt" and is_lewm_checkpoint(d)
    wm = load_lewm(d)
    assert wm.frameskip == 2  # (the test predictor takes 6 action inputs: 2 steps x 3)
    torch.save(sd, d / "weights_epoch_3.pt")
    with pytest.raises(JlawError, match=r"several LeWM weight files \(weights_epoch_2\.pt, weights_epoch_3\.pt\)"):
        load_lewm(d)
    torch.save(sd, d / "weights.pt")
    assert resolve_lewm_weights(d) == d / "weights.pt"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(JlawError, match="no LeWM weights"):
        resolve_lewm_weights(empty)
    assert not is_lewm_checkpoint(empty) and not is_lewm_checkpoint(tmp_path / "missing")


def test_lewm_frameskip_must_divide_the_action_inputs(tmp_path):
    d = _write_release(tmp_path / "a", _lewm_state(4), {**_lewm_config(), "frameskip": 7})
    with pytest.raises(JlawError, match="frameskip = 7 but the predictor takes"):
        load_lewm(d)


def test_jlaw_checkpoint_dir_is_not_taken_for_a_lewm(tmp_path):
    wm = build_world_model(2, frameskip=1).eval()
    d = ckpt.save_checkpoint(tmp_path / "ck", wm)
    torch.save({}, d / "stray.pt")
    assert not is_lewm_checkpoint(d)
