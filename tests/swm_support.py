"""stable-worldmodel (swm) 0.1.1 for the interop tests: importing it, fixtures, a LeWM built from its own classes.

swm is installed by .ci/run with ``--no-deps`` (its metadata requires torchvision; PyPI's torchvision wheel is
CUDA-linked and does not import with the CPU torch). Every interop test skips when swm is not installed. swm
imports torchvision in one place (``policy.py``: ``from torchvision import tv_tensors``) and nothing on its data
or LeWM path uses it, so ``import_swm`` puts a stand-in module there only while swm is imported and removes it
afterwards (transformers probes ``find_spec("torchvision")`` and must see it absent again).
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from pathlib import Path

import pytest
import torch
from torch import nn


def import_swm():
    if "stable_worldmodel" in sys.modules:
        return sys.modules["stable_worldmodel"]
    stub = False
    try:
        import torchvision  # noqa: F401
    except Exception:  # not installed, or the CUDA wheel: "operator torchvision::nms does not exist"
        for k in [k for k in sys.modules if k == "torchvision" or k.startswith("torchvision.")]:
            del sys.modules[k]
        tv, tvt = types.ModuleType("torchvision"), types.ModuleType("torchvision.tv_tensors")
        tvt.Image = lambda x, *a, **k: x
        tv.tv_tensors = tvt
        sys.modules["torchvision"], sys.modules["torchvision.tv_tensors"] = tv, tvt
        stub = True
    try:
        import stable_worldmodel
    finally:
        if stub:
            del sys.modules["torchvision"], sys.modules["torchvision.tv_tensors"]
    return stable_worldmodel


def close(dataset) -> None:
    """Close the file an swm ``HDF5Dataset`` keeps open (SWMR): h5py refuses a second, non-SWMR handle on the
    same file in the same process while it is open."""
    f = getattr(dataset, "h5_file", None)
    if f is not None:
        f.close()
        dataset.h5_file = None


def missing(reason: str) -> None:
    """Skip, or fail where JLAW_REQUIRE_SWM=1 (.ci/run sets it: there the interop tests must run, not skip)."""
    if os.environ.get("JLAW_REQUIRE_SWM") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def swm(tmp_path_factory):
    """The real stable_worldmodel package (skips when it is not installed: ``find_spec``, not ``importorskip``,
    whose ImportError from a broken import would silently skip)."""
    if importlib.util.find_spec("stable_worldmodel") is None:
        missing("stable-worldmodel is not installed (.ci/run: pip install --no-deps stable-worldmodel==0.1.1)")
    # swm creates <STABLEWM_HOME>/datasets on every load_dataset and resolves relative names there
    os.environ["STABLEWM_HOME"] = str(tmp_path_factory.mktemp("stablewm_home"))
    return import_swm()


@pytest.fixture(scope="session")
def swm_lewm(swm):
    """swm with what its LeWM path needs: HF transformers (the encoder), hydra and omegaconf (save_/load_pretrained)."""
    for mod in ("transformers", "hydra", "omegaconf"):
        if importlib.util.find_spec(mod) is None:
            missing(f"{mod} is not installed (part of the swm test extra)")
    return swm


# --------------------------------------------------------------------------- a LeWM from swm's own classes

#: small sizes keep the tests fast on 2 cores; the layout is LeWM's (ViT + projector, AdaLN predictor, Embedder)
SMALL = dict(
    image=28,
    patch=14,
    width=64,
    depth=2,
    heads=2,
    embed=64,
    pred_depth=2,
    pred_heads=4,
    dim_head=16,
    mlp=128,
    proj_hidden=128,
    frameskip=5,
    action_dim=2,
    history=3,
)


def vit_kwargs(p=SMALL) -> dict:
    return dict(
        hidden_size=p["width"],
        num_hidden_layers=p["depth"],
        num_attention_heads=p["heads"],
        intermediate_size=4 * p["width"],
        image_size=p["image"],
        patch_size=p["patch"],
    )


def training_config(p=SMALL) -> dict:
    """The shape of the (resolved) Hydra config LeWM's training callback hands to ``save_pretrained``: the whole
    training config, the model under "model" with ``_target_`` keys, frameskip under data.dataset. The encoder
    target is stable_pretraining's ``vit_hf`` (which returns ``transformers.ViTModel(ViTConfig(...))``)."""
    bn = {"_target_": "torch.nn.BatchNorm1d", "_partial_": True}
    mlp = "stable_worldmodel.wm.lewm.module.MLP"
    vit = vit_kwargs(p)
    return {
        "output_model_name": "lewm",
        "img_size": p["image"],
        "wm": {"history_size": p["history"], "num_preds": 1, "action_dim": p["action_dim"]},
        "data": {"dataset": {"frameskip": p["frameskip"], "num_steps": 4, "keys_to_load": ["pixels", "action"]}},
        "model": {
            "_target_": "stable_worldmodel.wm.lewm.LeWM",
            "encoder": {
                "_target_": "stable_pretraining.backbone.utils.vit_hf",
                "size": "tiny",
                "pretrained": False,
                "use_mask_token": False,
                **vit,
            },
            "predictor": {
                "_target_": "stable_worldmodel.wm.lewm.module.Predictor",
                "num_frames": p["history"],
                "input_dim": p["embed"],
                "hidden_dim": p["embed"],
                "output_dim": p["embed"],
                "depth": p["pred_depth"],
                "heads": p["pred_heads"],
                "mlp_dim": p["mlp"],
                "dim_head": p["dim_head"],
                "dropout": 0.1,
                "emb_dropout": 0.0,
            },
            "action_encoder": {
                "_target_": "stable_worldmodel.wm.lewm.module.Embedder",
                "input_dim": p["frameskip"] * p["action_dim"],
                "emb_dim": p["embed"],
            },
            "projector": {
                "_target_": mlp,
                "input_dim": p["width"],
                "output_dim": p["embed"],
                "hidden_dim": p["proj_hidden"],
                "norm_fn": bn,
            },
            "pred_proj": {
                "_target_": mlp,
                "input_dim": p["embed"],
                "output_dim": p["embed"],
                "hidden_dim": p["proj_hidden"],
                "norm_fn": bn,
            },
        },
    }


def build_lewm(p=SMALL, seed=0):
    """A randomised LeWM of swm's classes + HF ViTModel, BatchNorm statistics randomised too, in eval mode."""
    from stable_worldmodel.wm.lewm import LeWM
    from stable_worldmodel.wm.lewm.module import MLP, Embedder, Predictor
    from transformers import ViTConfig, ViTModel

    torch.manual_seed(seed)
    enc = ViTModel(ViTConfig(**vit_kwargs(p)), add_pooling_layer=False, use_mask_token=False)
    pred = Predictor(
        num_frames=p["history"],
        input_dim=p["embed"],
        hidden_dim=p["embed"],
        output_dim=p["embed"],
        depth=p["pred_depth"],
        heads=p["pred_heads"],
        mlp_dim=p["mlp"],
        dim_head=p["dim_head"],
        dropout=0.1,
        emb_dropout=0.0,
    )
    act = Embedder(input_dim=p["frameskip"] * p["action_dim"], emb_dim=p["embed"])
    proj = MLP(input_dim=p["width"], output_dim=p["embed"], hidden_dim=p["proj_hidden"], norm_fn=nn.BatchNorm1d)
    head = MLP(input_dim=p["embed"], output_dim=p["embed"], hidden_dim=p["proj_hidden"], norm_fn=nn.BatchNorm1d)
    model = LeWM(encoder=enc, predictor=pred, action_encoder=act, projector=proj, pred_proj=head)
    with torch.no_grad():  # AdaLN-zero starts at zero: randomise everything so that a comparison means something,
        for name, prm in model.named_parameters():  # the action path strongly (predictions must depend on actions)
            strong = name.startswith("action_encoder.") or "adaLN_modulation" in name
            prm.add_((0.3 if strong else 0.05) * torch.randn_like(prm))
        for m in model.modules():
            if isinstance(m, nn.BatchNorm1d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return model.eval()


def save_like_training(model, cache_dir, epoch=3, p=SMALL) -> Path:
    """``swm.wm.utils.save_pretrained`` as LeWM's training callback calls it -> <cache_dir>/checkpoints/lewm/."""
    from omegaconf import OmegaConf
    from stable_worldmodel.wm.utils import save_pretrained

    save_pretrained(
        model,
        run_name="lewm",
        config=OmegaConf.create(training_config(p)),
        filename=f"weights_epoch_{epoch}.pt",
        cache_dir=str(cache_dir),
    )
    return Path(cache_dir) / "checkpoints" / "lewm"


def swm_latents(model, x):
    """swm's own ``LeWM.encode`` on preprocessed pixels (B, 3, H, W), as one-frame clips -> (B, D)."""
    with torch.no_grad():
        return model.encode({"pixels": x[:, None]})["emb"][:, 0]
