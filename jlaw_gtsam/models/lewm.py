"""LeWM checkpoints (``weights.pt`` or ``weights_epoch_N.pt`` + ``config.json``): loading, and exporting for
stable-worldmodel.

``export_lewm`` writes the reverse: a folder stable-worldmodel 0.1.1's ``load_pretrained`` instantiates
(``config.json`` with Hydra ``_target_`` keys: its ``LeWM``, ``Predictor``, ``Embedder``, ``MLP`` and a
``transformers.ViTModel``; the ViT's tensor names of the transformers major version in use).

The release (``weights.pt``, ~70 MB, not reachable from here) is a torch
state dict of LeWM's ``JEPA`` module (``encoder``, ``projector``,
``predictor``, ``action_encoder``, ``pred_proj``), read here with
``torch.load(weights_only=True)`` only. Its names are mapped onto this
package's ``ViTEncoder`` (the encoder and ``projector``) and
``TransformerPredictor`` (``predictor``, ``action_encoder``, ``pred_proj``).

ASSUMED LeWM NAMES (all of them are in ``_RULES`` below; ``{i}`` a block index)

  encoder (a HuggingFace ``ViTModel``, no pooler, no mask token)
    encoder.embeddings.cls_token                          -> encoder.cls_token
    encoder.embeddings.position_embeddings                -> encoder.pos_embed
    encoder.embeddings.patch_embeddings.projection.*      -> encoder.patch_embed.*
    encoder.encoder.layer.{i}.layernorm_before.*          -> encoder.blocks.{i}.norm1.*
    encoder.encoder.layer.{i}.attention.attention.query.* -> encoder.blocks.{i}.attn.q.*   (key -> k, value -> v)
    encoder.encoder.layer.{i}.attention.output.dense.*    -> encoder.blocks.{i}.attn.proj.*
    encoder.encoder.layer.{i}.layernorm_after.*           -> encoder.blocks.{i}.norm2.*
    encoder.encoder.layer.{i}.intermediate.dense.*        -> encoder.blocks.{i}.fc1.*
    encoder.encoder.layer.{i}.output.dense.*              -> encoder.blocks.{i}.fc2.*
    encoder.layernorm.*                                   -> encoder.norm.*
    also accepted: encoder.layers.{i}.attention.{q,k,v,o}_proj.*, encoder.layers.{i}.mlp.fc{1,2}.*,
    encoder.layers.{i}.layernorm_{before,after}.*  (the renamed layout of newer stable-pretraining)
  projector (MLP: Linear, BatchNorm1d, GELU, Linear)
    projector.net.0.* / net.1.* / net.3.*                 -> encoder.projector.fc1.* / bn.* / fc2.*
  predictor (ARPredictor)
    predictor.pos_embedding                               -> predictor.pos_embed
    predictor.transformer.layers.{i}.attn.norm.*          -> predictor.blocks.{i}.attn.norm.*
    predictor.transformer.layers.{i}.attn.to_qkv.weight   -> predictor.blocks.{i}.attn.qkv.weight
    predictor.transformer.layers.{i}.attn.to_out.0.*      -> predictor.blocks.{i}.attn.out.*
    predictor.transformer.layers.{i}.mlp.net.0.* / 1.* / 4.* -> predictor.blocks.{i}.mlp.norm.* / fc1.* / fc2.*
    predictor.transformer.layers.{i}.adaLN_modulation.1.* -> predictor.blocks.{i}.modulation.*
    predictor.transformer.norm.*                          -> predictor.norm.*
    predictor.transformer.{input,cond,output}_proj.*      -> predictor.{input,cond,output}_proj.*
  action_encoder (Embedder: Conv1d k=1, Linear, SiLU, Linear)
    action_encoder.patch_embed.*                          -> predictor.action_encoder.smooth.*
                                                             (Conv1d weight (o, i, 1) -> Linear (o, i))
    action_encoder.embed.0.* / embed.2.*                  -> predictor.action_encoder.fc1.* / fc2.*
  pred_proj (MLP like the projector)
    pred_proj.net.0.* / net.1.* / net.3.*                 -> predictor.out_projector.fc1.* / bn.* / fc2.*
  ignored if present: encoder.pooler.*, encoder.embeddings.mask_token
  stripped prefixes: "model.", "module.", "_orig_mod."; a dict holding "state_dict" or "model" is unwrapped.

ASSUMED config.json (the release's, keys read when present, else inferred from the tensor shapes):
  {"encoder": {"size": "tiny", "patch_size": 14, "image_size": 224, [ViTConfig overrides such as
               "hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "layer_norm_eps"]},
   "predictor": {"num_frames": 3, "depth": 6, "heads": 16, "dim_head": 64, "mlp_dim": 2048,
                 "input_dim": 192, "hidden_dim": 192, "output_dim": 192, ...},
   "action_encoder": {"input_dim": 10, "emb_dim": 192, ["smoothed_dim", "mlp_scale"]},
   "projector": {...}, "pred_proj": {...}}
  (a whole Hydra config with these under "model" is accepted too, as stable-worldmodel's training callback
  saves it; "_target_" keys are ignored; an encoder given as {"_target_": "transformers.ViTModel",
  "config": {ViTConfig keys}} is read from its "config"; frameskip from "frameskip", "data.frameskip" or
  "data.dataset.frameskip").

Where the weights are (``resolve_lewm_weights``): a ``.pt`` file, or a folder holding ``weights.pt`` or
exactly one ``*.pt`` (LeWM's training callback writes ``weights_epoch_N.pt``); a folder with several and no
``weights.pt`` is refused naming them, as stable-worldmodel's own resolver refuses it.

Semantics assumed (and reproduced): HF ViT pre-norm blocks with exact GELU and
LayerNorm eps 1e-12, CLS = token 0 of the final LayerNorm output; the
predictor's AdaLN-zero chunks in the order (shift, scale, gate) for attention
then for the MLP, ``x * (1 + scale) + shift``; a LayerNorm inside the
attention and the feed-forward; qkv split as (q, k, v), heads as (h d).
Actions are z-scored by LeWM with dataset statistics that are not in the
checkpoint: pass ``action_mean`` / ``action_std``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from jlaw_gtsam.models.world_model import WorldModel

import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.checkpoint import check_state, safe_torch_load
from jlaw_gtsam.models.encoder import ViTEncoder
from jlaw_gtsam.models.predictor import TransformerPredictor

WEIGHTS = "weights.pt"
CONFIG = "config.json"

# (LeWM name pattern, our name); applied first-match. \1 is the block index.
_RULES: list[tuple[str, str]] = [
    # --- encoder: HuggingFace ViTModel
    (r"encoder\.embeddings\.cls_token", "encoder.cls_token"),
    (r"encoder\.embeddings\.position_embeddings", "encoder.pos_embed"),
    (r"encoder\.embeddings\.patch_embeddings\.projection\.(weight|bias)", r"encoder.patch_embed.\1"),
    (r"encoder\.encoder\.layer\.(\d+)\.layernorm_before\.(weight|bias)", r"encoder.blocks.\1.norm1.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.attention\.attention\.query\.(weight|bias)", r"encoder.blocks.\1.attn.q.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.attention\.attention\.key\.(weight|bias)", r"encoder.blocks.\1.attn.k.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.attention\.attention\.value\.(weight|bias)", r"encoder.blocks.\1.attn.v.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.attention\.output\.dense\.(weight|bias)", r"encoder.blocks.\1.attn.proj.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.layernorm_after\.(weight|bias)", r"encoder.blocks.\1.norm2.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.intermediate\.dense\.(weight|bias)", r"encoder.blocks.\1.fc1.\2"),
    (r"encoder\.encoder\.layer\.(\d+)\.output\.dense\.(weight|bias)", r"encoder.blocks.\1.fc2.\2"),
    (r"encoder\.layernorm\.(weight|bias)", r"encoder.norm.\1"),
    # --- encoder: renamed layout (newer stable-pretraining)
    (r"encoder\.layers\.(\d+)\.layernorm_before\.(weight|bias)", r"encoder.blocks.\1.norm1.\2"),
    (r"encoder\.layers\.(\d+)\.layernorm_after\.(weight|bias)", r"encoder.blocks.\1.norm2.\2"),
    (r"encoder\.layers\.(\d+)\.attention\.q_proj\.(weight|bias)", r"encoder.blocks.\1.attn.q.\2"),
    (r"encoder\.layers\.(\d+)\.attention\.k_proj\.(weight|bias)", r"encoder.blocks.\1.attn.k.\2"),
    (r"encoder\.layers\.(\d+)\.attention\.v_proj\.(weight|bias)", r"encoder.blocks.\1.attn.v.\2"),
    (r"encoder\.layers\.(\d+)\.attention\.o_proj\.(weight|bias)", r"encoder.blocks.\1.attn.proj.\2"),
    (r"encoder\.layers\.(\d+)\.mlp\.fc1\.(weight|bias)", r"encoder.blocks.\1.fc1.\2"),
    (r"encoder\.layers\.(\d+)\.mlp\.fc2\.(weight|bias)", r"encoder.blocks.\1.fc2.\2"),
    # --- projector
    (r"projector\.net\.0\.(weight|bias)", r"encoder.projector.fc1.\1"),
    (r"projector\.net\.1\.(weight|bias|running_mean|running_var|num_batches_tracked)", r"encoder.projector.bn.\1"),
    (r"projector\.net\.3\.(weight|bias)", r"encoder.projector.fc2.\1"),
    # --- predictor
    (r"predictor\.pos_embedding", "predictor.pos_embed"),
    (r"predictor\.transformer\.layers\.(\d+)\.attn\.norm\.(weight|bias)", r"predictor.blocks.\1.attn.norm.\2"),
    (r"predictor\.transformer\.layers\.(\d+)\.attn\.to_qkv\.weight", r"predictor.blocks.\1.attn.qkv.weight"),
    (r"predictor\.transformer\.layers\.(\d+)\.attn\.to_out\.0\.(weight|bias)", r"predictor.blocks.\1.attn.out.\2"),
    (r"predictor\.transformer\.layers\.(\d+)\.mlp\.net\.0\.(weight|bias)", r"predictor.blocks.\1.mlp.norm.\2"),
    (r"predictor\.transformer\.layers\.(\d+)\.mlp\.net\.1\.(weight|bias)", r"predictor.blocks.\1.mlp.fc1.\2"),
    (r"predictor\.transformer\.layers\.(\d+)\.mlp\.net\.4\.(weight|bias)", r"predictor.blocks.\1.mlp.fc2.\2"),
    (
        r"predictor\.transformer\.layers\.(\d+)\.adaLN_modulation\.1\.(weight|bias)",
        r"predictor.blocks.\1.modulation.\2",
    ),
    (r"predictor\.transformer\.norm\.(weight|bias)", r"predictor.norm.\1"),
    (r"predictor\.transformer\.(input_proj|cond_proj|output_proj)\.(weight|bias)", r"predictor.\1.\2"),
    # --- action encoder
    (r"action_encoder\.patch_embed\.(weight|bias)", r"predictor.action_encoder.smooth.\1"),
    (r"action_encoder\.embed\.0\.(weight|bias)", r"predictor.action_encoder.fc1.\1"),
    (r"action_encoder\.embed\.2\.(weight|bias)", r"predictor.action_encoder.fc2.\1"),
    # --- predictor head
    (r"pred_proj\.net\.0\.(weight|bias)", r"predictor.out_projector.fc1.\1"),
    (
        r"pred_proj\.net\.1\.(weight|bias|running_mean|running_var|num_batches_tracked)",
        r"predictor.out_projector.bn.\1",
    ),
    (r"pred_proj\.net\.3\.(weight|bias)", r"predictor.out_projector.fc2.\1"),
]
_COMPILED = [(re.compile(p + r"\Z"), r) for p, r in _RULES]
_IGNORED = [re.compile(p) for p in (r"encoder\.pooler\.", r"encoder\.embeddings\.mask_token\Z")]
_PREFIXES = ("model.", "module.", "_orig_mod.")
_VIT_SIZES = {"tiny": (192, 12, 3), "small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16)}


def translate_name(name: str) -> str | None:
    """Our parameter name for a LeWM name; None for a name that is known and ignored. Raises for an unknown name."""
    for prefix in _PREFIXES:
        while name.startswith(prefix):
            name = name[len(prefix) :]
    if any(p.match(name) for p in _IGNORED):
        return None
    for pat, rep in _COMPILED:
        if pat.match(name):
            return pat.sub(rep, name)
    raise KeyError(name)


def translate_state_dict(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """LeWM state dict -> ours ("encoder.*", "predictor.*"); unknown names are listed in one JlawError."""
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for name, t in state.items():
        if not isinstance(t, torch.Tensor):
            raise JlawError(f"entry {name!r} of the LeWM weights is a {type(t).__name__}, not a tensor")
        try:
            ours = translate_name(name)
        except KeyError:
            unknown.append(name)
            continue
        if ours is None:
            continue
        if ours.endswith("action_encoder.smooth.weight") and t.ndim == 3:
            if t.shape[-1] != 1:
                raise JlawError(f"LeWM tensor {name!r} has shape {tuple(t.shape)}: a kernel-1 Conv1d was expected")
            t = t[..., 0]
        if ours in out:
            raise JlawError(f"LeWM weights hold two tensors for {ours!r} (one is {name!r})")
        out[ours] = t
    if unknown:
        shown = ", ".join(repr(n) for n in sorted(unknown)[:8])
        more = f" and {len(unknown) - 8} more" if len(unknown) > 8 else ""
        raise JlawError(
            f"LeWM weights hold tensor names this loader does not know: {shown}{more} "
            f"(the assumed names are listed in jlaw_gtsam/models/lewm.py)"
        )
    return out


# ---------------------------------------------------------------------------
# Architecture from config.json and the tensor shapes


def _value(cfg: Mapping, key: str, default=None):
    v = cfg.get(key, default) if isinstance(cfg, Mapping) else default
    if isinstance(v, str) and v.startswith("${"):  # an unresolved Hydra interpolation
        return default
    return v


def _require(state, name):
    if name not in state:
        raise JlawError(f"LeWM weights lack the tensor {name!r} (after renaming; see jlaw_gtsam/models/lewm.py)")
    return state[name]


def _agree(what: str, from_config, from_weights, tensor: str):
    if from_config is not None and int(from_config) != int(from_weights):
        raise JlawError(f"config.json gives {what} = {from_config} but tensor {tensor!r} implies {from_weights}")
    return int(from_weights)


def _encoder_config(cfg: Mapping, proj: Mapping, state: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    if isinstance(cfg, Mapping) and isinstance(cfg.get("config"), Mapping):  # transformers.ViTModel(config=...)
        cfg = {**cfg, **cfg["config"]}
    size = _value(cfg, "size", "tiny")
    if size not in _VIT_SIZES:
        raise JlawError(f"unknown ViT size {size!r} in config.json; known: {sorted(_VIT_SIZES)}")
    width0, depth0, heads0 = _VIT_SIZES[size]
    width_cfg = _value(cfg, "hidden_size", width0)
    pw = _require(state, "encoder.patch_embed.weight")
    width = _agree(
        "encoder hidden_size", width_cfg, pw.shape[0], "encoder.embeddings.patch_embeddings.projection.weight"
    )
    patch = _agree(
        "encoder patch_size",
        _value(cfg, "patch_size"),
        pw.shape[-1],
        "encoder.embeddings.patch_embeddings.projection.weight",
    )
    n_pos = _require(state, "encoder.pos_embed").shape[1] - 1
    side = int(round(n_pos**0.5))
    if side * side != n_pos:
        raise JlawError(f"encoder position embeddings hold {n_pos} patches, not a square grid")
    image = _agree(
        "encoder image_size", _value(cfg, "image_size"), side * patch, "encoder.embeddings.position_embeddings"
    )
    depth = len({k.split(".")[2] for k in state if k.startswith("encoder.blocks.")})
    depth = _agree(
        "encoder num_hidden_layers", _value(cfg, "num_hidden_layers", depth0), depth, "encoder.encoder.layer.*"
    )
    mlp_dim = _agree(
        "encoder intermediate_size",
        _value(cfg, "intermediate_size", 4 * width),
        _require(state, "encoder.blocks.0.fc1.weight").shape[0],
        "encoder.encoder.layer.0.intermediate.dense.weight",
    )
    heads = int(_value(cfg, "num_attention_heads", heads0))
    has_proj = "encoder.projector.fc1.weight" in state
    hidden = state["encoder.projector.fc1.weight"].shape[0] if has_proj else 0
    latent = state["encoder.projector.fc2.weight"].shape[0] if has_proj else width
    if has_proj:
        _agree("projector hidden_dim", _value(proj, "hidden_dim"), hidden, "projector.net.0.weight")
        _agree("projector output_dim", _value(proj, "output_dim"), latent, "projector.net.3.weight")
    return dict(
        image_size=image,
        patch_size=patch,
        width=width,
        depth=depth,
        heads=heads,
        mlp_dim=mlp_dim,
        latent_dim=latent,
        projector_hidden=hidden,
        ln_eps=float(_value(cfg, "layer_norm_eps", 1e-12)),
    )


def _predictor_config(
    cfg: Mapping, act: Mapping, head: Mapping, state: Mapping[str, torch.Tensor], latent_dim: int
) -> dict[str, Any]:
    pos = _require(state, "predictor.pos_embed")
    history = _agree("predictor num_frames", _value(cfg, "num_frames"), pos.shape[1], "predictor.pos_embedding")
    _agree("predictor input_dim", _value(cfg, "input_dim"), pos.shape[2], "predictor.pos_embedding")
    if pos.shape[2] != latent_dim:
        raise JlawError(
            f"predictor input_dim {pos.shape[2]} (predictor.pos_embedding) differs from the encoder's "
            f"latent dim {latent_dim}"
        )
    depth = len({k.split(".")[2] for k in state if k.startswith("predictor.blocks.")})
    depth = _agree("predictor depth", _value(cfg, "depth"), depth, "predictor.transformer.layers.*")
    hidden = _agree(
        "predictor hidden_dim",
        _value(cfg, "hidden_dim"),
        _require(state, "predictor.blocks.0.modulation.weight").shape[1],
        "predictor.transformer.layers.0.adaLN_modulation.1.weight",
    )
    inner3 = _require(state, "predictor.blocks.0.attn.qkv.weight").shape[0]
    heads, dim_head = _value(cfg, "heads"), _value(cfg, "dim_head", 64)
    if heads is None:
        heads = inner3 // (3 * int(dim_head))
    if 3 * int(heads) * int(dim_head) != inner3:
        raise JlawError(
            f"config.json gives heads = {heads}, dim_head = {dim_head}, but tensor "
            f"'predictor.transformer.layers.0.attn.to_qkv.weight' has {inner3} rows, not "
            f"3 x {heads} x {dim_head}"
        )
    mlp_dim = _agree(
        "predictor mlp_dim",
        _value(cfg, "mlp_dim"),
        _require(state, "predictor.blocks.0.mlp.fc1.weight").shape[0],
        "predictor.transformer.layers.0.mlp.net.1.weight",
    )
    smooth = _require(state, "predictor.action_encoder.smooth.weight")
    action_dim = _agree(
        "action_encoder input_dim", _value(act, "input_dim"), smooth.shape[1], "action_encoder.patch_embed.weight"
    )
    _agree(
        "action_encoder smoothed_dim", _value(act, "smoothed_dim"), smooth.shape[0], "action_encoder.patch_embed.weight"
    )
    fc1 = _require(state, "predictor.action_encoder.fc1.weight")
    if fc1.shape[0] % latent_dim:
        raise JlawError(f"action_encoder.embed.0.weight has {fc1.shape[0]} rows, not a multiple of {latent_dim}")
    scale = _agree(
        "action_encoder mlp_scale",
        _value(act, "mlp_scale"),
        fc1.shape[0] // latent_dim,
        "action_encoder.embed.0.weight",
    )
    has_head = "predictor.out_projector.fc1.weight" in state
    head_hidden = state["predictor.out_projector.fc1.weight"].shape[0] if has_head else 0
    if has_head:
        _agree("pred_proj hidden_dim", _value(head, "hidden_dim"), head_hidden, "pred_proj.net.0.weight")
    return dict(
        latent_dim=latent_dim,
        action_dim=action_dim,
        history=history,
        depth=depth,
        heads=int(heads),
        dim_head=int(dim_head),
        mlp_dim=mlp_dim,
        hidden_dim=hidden,
        action_smoothed_dim=smooth.shape[0],
        action_mlp_scale=scale,
        dropout=float(_value(cfg, "dropout", 0.0) or 0.0),
        out_projector_hidden=head_hidden,
    )


def _unwrap(obj, path: Path) -> Mapping[str, torch.Tensor]:
    for key in ("state_dict", "model"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
    if not isinstance(obj, Mapping) or not obj:
        raise JlawError(f"{path} does not hold a state dict (a mapping of names to tensors)")
    return obj


def resolve_lewm_weights(path) -> Path:
    """The weights file of a LeWM checkpoint: ``path`` itself if a file, else the folder's ``weights.pt``, else
    its only ``*.pt``; a folder with several ``*.pt`` and no ``weights.pt`` is refused naming them."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise JlawError(f"no LeWM checkpoint at {path} (neither a .pt file nor a folder)")
    if (path / WEIGHTS).is_file():
        return path / WEIGHTS
    found = sorted(p.name for p in path.glob("*.pt") if p.is_file())
    if len(found) == 1:
        return path / found[0]
    if not found:
        raise JlawError(f"no LeWM weights in {path}: it has no {WEIGHTS} and no other *.pt file")
    raise JlawError(f"{path} holds several LeWM weight files ({', '.join(found)}) and no {WEIGHTS}; pass the file")


def read_lewm_config(weights) -> dict[str, Any]:
    """The ``config.json`` beside a LeWM weights file (``{}`` when there is none), model part at the top level."""
    cfg_path = Path(weights).parent / CONFIG
    if not cfg_path.is_file():
        return {}
    try:
        cfg = json.loads(cfg_path.read_text())
    except ValueError as exc:
        raise JlawError(f"{cfg_path} is not valid JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise JlawError(f"cannot read {cfg_path}: {exc}") from None
    if not isinstance(cfg, dict):
        raise JlawError(f"{cfg_path} must hold a JSON object")
    if "encoder" not in cfg and isinstance(cfg.get("model"), dict):
        cfg = {**cfg["model"], **{k: v for k, v in cfg.items() if k != "model"}}
    return cfg


def is_lewm_checkpoint(path) -> bool:
    """Whether ``path`` looks like a LeWM / stable-worldmodel checkpoint: a ``.pt`` file, or a folder with a
    ``*.pt`` whose ``config.json`` (if any) is not a jlaw checkpoint config."""
    path = Path(path)
    if path.is_file():
        return path.suffix == ".pt"
    if not path.is_dir() or not any(p.is_file() for p in path.glob("*.pt")):
        return False
    try:
        cfg = json.loads((path / CONFIG).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return True
    return not (isinstance(cfg, dict) and cfg.get("format") == "jlaw-checkpoint")


def lewm_frameskip(cfg: Mapping, action_dim: int) -> int:
    """Raw steps per model step from a LeWM config: ``frameskip``, ``data.frameskip`` or
    ``data.dataset.frameskip`` (stable-worldmodel's training config), else 5 for 10 action inputs, else 1."""
    data = cfg.get("data") if isinstance(cfg.get("data"), Mapping) else {}
    dataset = data.get("dataset") if isinstance(data.get("dataset"), Mapping) else {}
    for where, value in (
        ("frameskip", _value(cfg, "frameskip")),
        ("data.frameskip", _value(data, "frameskip")),
        ("data.dataset.frameskip", _value(dataset, "frameskip")),
    ):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value or value < 1:
            raise JlawError(f"config.json gives {where} = {value!r}; it must be an integer >= 1")
        if action_dim % int(value):
            raise JlawError(
                f"config.json gives {where} = {value} but the predictor takes {action_dim} action inputs, "
                f"not a multiple of it"
            )
        return int(value)
    return 5 if action_dim == 10 else 1


def load_lewm(path, action_mean=None, action_std=None, frameskip: int | None = None, device="cpu") -> WorldModel:
    """A ``WorldModel`` (ViTEncoder + TransformerPredictor) from a LeWM checkpoint.

    ``path``: a ``.pt`` weights file with ``config.json`` beside it, or a folder
    (see ``resolve_lewm_weights``). ``action_mean`` / ``action_std`` (of the
    predictor's ``frameskip x action_dim`` inputs) are the z-scoring statistics
    of the training actions; without them the config's ``jlaw_action_mean`` /
    ``jlaw_action_std`` (written by ``export_lewm``) are used, else the
    predictor sees actions unscaled. ``frameskip`` (metadata for building
    actions from raw steps) defaults to the config's (``lewm_frameskip``). The
    model is returned in eval mode.
    """
    from jlaw_gtsam.models.world_model import WorldModel

    weights = resolve_lewm_weights(path)
    cfg = read_lewm_config(weights)
    state = translate_state_dict(_unwrap(safe_torch_load(weights), weights))
    enc_cfg = _encoder_config(cfg.get("encoder") or {}, cfg.get("projector") or {}, state)
    pred_cfg = _predictor_config(
        cfg.get("predictor") or {},
        cfg.get("action_encoder") or {},
        cfg.get("pred_proj") or {},
        state,
        enc_cfg["latent_dim"],
    )
    pixel = {k: cfg[f"jlaw_pixel_{k}"] for k in ("mean", "std") if isinstance(cfg.get(f"jlaw_pixel_{k}"), list)}
    encoder = ViTEncoder(**enc_cfg, **pixel)
    if action_mean is None and action_std is None:
        action_mean, action_std = cfg.get("jlaw_action_mean"), cfg.get("jlaw_action_std")
    predictor = TransformerPredictor(**pred_cfg, action_mean=action_mean, action_std=action_std)
    expected = {
        **{f"encoder.{k}": v for k, v in encoder.state_dict().items()},
        **{f"predictor.{k}": v for k, v in predictor.state_dict().items()},
    }
    # BatchNorm's counter is bookkeeping only; some saves drop it
    for k in list(expected):
        if k.endswith("num_batches_tracked") and k not in state:
            state[k] = torch.zeros((), dtype=torch.long)
    check_state(expected, state, f"{weights} (names mapped to this package's)", "config.json and the shapes")
    encoder.load_state_dict({k[8:]: v for k, v in state.items() if k.startswith("encoder.")}, strict=True)
    predictor.load_state_dict({k[10:]: v for k, v in state.items() if k.startswith("predictor.")}, strict=True)
    if frameskip is None:
        frameskip = lewm_frameskip(cfg, pred_cfg["action_dim"])
    return WorldModel(encoder, predictor, int(frameskip)).to(device).eval()


# ---------------------------------------------------------------------------
# Writing the layout (interoperability, and to test the loader)


def lewm_state_dict(model) -> dict[str, torch.Tensor]:
    """Our WorldModel (ViTEncoder + TransformerPredictor) as a state dict with LeWM's names (inverse of the rules)."""
    if not isinstance(model.encoder, ViTEncoder) or not isinstance(model.predictor, TransformerPredictor):
        raise JlawError("only a ViTEncoder + TransformerPredictor world model has a LeWM layout")
    ours = {
        **{f"encoder.{k}": v for k, v in model.encoder.state_dict().items()},
        **{f"predictor.{k}": v for k, v in model.predictor.state_dict().items()},
    }
    inverse = {}
    for name in _lewm_names(model):
        inverse[translate_name(name)] = name
    out = {}
    for k, v in ours.items():
        if k not in inverse:
            raise JlawError(f"no LeWM name for {k!r}")
        v = v.detach().cpu().clone()
        if k == "predictor.action_encoder.smooth.weight":
            v = v[..., None]
        out[inverse[k]] = v
    return out


def _lewm_names(model) -> list[str]:
    e, p = model.encoder, model.predictor
    names = [
        "encoder.embeddings.cls_token",
        "encoder.embeddings.position_embeddings",
        "encoder.embeddings.patch_embeddings.projection.weight",
        "encoder.embeddings.patch_embeddings.projection.bias",
        "encoder.layernorm.weight",
        "encoder.layernorm.bias",
    ]
    for i in range(len(e.blocks)):
        b = f"encoder.encoder.layer.{i}."
        for part in (
            "layernorm_before",
            "layernorm_after",
            "attention.attention.query",
            "attention.attention.key",
            "attention.attention.value",
            "attention.output.dense",
            "intermediate.dense",
            "output.dense",
        ):
            names += [b + part + ".weight", b + part + ".bias"]
    for head, mod in (("projector", e.projector), ("pred_proj", p.out_projector)):
        if hasattr(mod, "bn"):
            names += [f"{head}.net.0.weight", f"{head}.net.0.bias", f"{head}.net.3.weight", f"{head}.net.3.bias"]
            names += [
                f"{head}.net.1.{s}" for s in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
            ]
    names.append("predictor.pos_embedding")
    for i in range(len(p.blocks)):
        b = f"predictor.transformer.layers.{i}."
        names += [
            b + "attn.norm.weight",
            b + "attn.norm.bias",
            b + "attn.to_qkv.weight",
            b + "attn.to_out.0.weight",
            b + "attn.to_out.0.bias",
        ]
        for j in (0, 1, 4):
            names += [b + f"mlp.net.{j}.weight", b + f"mlp.net.{j}.bias"]
        names += [b + "adaLN_modulation.1.weight", b + "adaLN_modulation.1.bias"]
    names += ["predictor.transformer.norm.weight", "predictor.transformer.norm.bias"]
    for proj in ("input_proj", "cond_proj", "output_proj"):
        if isinstance(getattr(p, proj), torch.nn.Linear):
            names += [f"predictor.transformer.{proj}.weight", f"predictor.transformer.{proj}.bias"]
    names += [
        "action_encoder.patch_embed.weight",
        "action_encoder.patch_embed.bias",
        "action_encoder.embed.0.weight",
        "action_encoder.embed.0.bias",
        "action_encoder.embed.2.weight",
        "action_encoder.embed.2.bias",
    ]
    return names


_SWM = "stable_worldmodel.wm.lewm"
_V5_RULES = [
    (re.compile(r"encoder\.encoder\.layer\.(\d+)\.attention\.attention\.(query|key|value)\.(weight|bias)\Z"), None),
    (
        re.compile(r"encoder\.encoder\.layer\.(\d+)\.attention\.output\.dense\.(weight|bias)\Z"),
        r"encoder.layers.\1.attention.o_proj.\2",
    ),
    (
        re.compile(r"encoder\.encoder\.layer\.(\d+)\.intermediate\.dense\.(weight|bias)\Z"),
        r"encoder.layers.\1.mlp.fc1.\2",
    ),
    (re.compile(r"encoder\.encoder\.layer\.(\d+)\.output\.dense\.(weight|bias)\Z"), r"encoder.layers.\1.mlp.fc2.\2"),
    (
        re.compile(r"encoder\.encoder\.layer\.(\d+)\.(layernorm_before|layernorm_after)\.(weight|bias)\Z"),
        r"encoder.layers.\1.\2.\3",
    ),
]


def transformers5_name(name: str) -> str:
    """A HF ViT name of transformers 4 (``encoder.encoder.layer.{i}.attention.attention.query.weight``) as
    transformers 5 names it (``encoder.layers.{i}.attention.q_proj.weight``); other names unchanged."""
    for pat, rep in _V5_RULES:
        m = pat.match(name)
        if m and rep is None:
            return f"encoder.layers.{m[1]}.attention.{m[2][0]}_proj.{m[3]}"
        if m:
            return pat.sub(rep, name)
    return name


def installed_transformers_names() -> str:
    """ "4" or "5": the ViT naming of the installed transformers (its major version; "5" when it is absent)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major = int(version("transformers").split(".")[0])
    except (PackageNotFoundError, ValueError):
        return "5"
    return "4" if major < 5 else "5"


def _mlp_target(mod, in_dim: int, out_dim: int, what: str):
    if isinstance(mod, torch.nn.Identity):
        return None
    if not hasattr(mod, "bn"):
        raise JlawError(f"the {what} is a {type(mod).__name__}; a LeWM {what} is an MLP with BatchNorm or none")
    return {
        "_target_": f"{_SWM}.module.MLP",
        "input_dim": in_dim,
        "hidden_dim": mod.fc1.out_features,
        "output_dim": out_dim,
        "norm_fn": {"_target_": "torch.nn.BatchNorm1d", "_partial_": True},
    }


def lewm_config(model, transformers_names: str = "5", action_convention: str | None = None) -> dict[str, Any]:
    """The ``config.json`` of ``export_lewm``: stable-worldmodel's LeWM as Hydra ``_target_`` nodes at the top
    level (what ``stable_worldmodel.wm.utils.load_pretrained`` instantiates), the encoder as
    ``transformers.ViTModel(ViTConfig(...))``, and jlaw's own metadata as top-level ``jlaw_*`` / ``frameskip``
    keys (LeWM's constructor takes and ignores extra keyword arguments)."""
    e, p = model.encoder.config(), model.predictor.config()
    if p["heads"] == 1 and p["dim_head"] == p["hidden_dim"]:
        raise JlawError("a predictor with one head of the full width has no attention output layer in LeWM")
    cfg: dict[str, Any] = {
        "_target_": f"{_SWM}.LeWM",
        "encoder": {
            "_target_": "transformers.ViTModel",
            "config": {
                "_target_": "transformers.ViTConfig",
                "hidden_size": e["width"],
                "num_hidden_layers": e["depth"],
                "num_attention_heads": e["heads"],
                "intermediate_size": e["mlp_dim"],
                "image_size": e["image_size"],
                "patch_size": e["patch_size"],
                "layer_norm_eps": e["ln_eps"],
            },
            "add_pooling_layer": False,
            "use_mask_token": False,
        },
        "predictor": {
            "_target_": f"{_SWM}.module.Predictor",
            "num_frames": p["history"],
            "input_dim": p["latent_dim"],
            "hidden_dim": p["hidden_dim"],
            "output_dim": p["latent_dim"],
            "depth": p["depth"],
            "heads": p["heads"],
            "mlp_dim": p["mlp_dim"],
            "dim_head": p["dim_head"],
            "dropout": p["dropout"],
            "emb_dropout": 0.0,
        },
        "action_encoder": {
            "_target_": f"{_SWM}.module.Embedder",
            "input_dim": p["action_dim"],
            "smoothed_dim": p["action_smoothed_dim"],
            "emb_dim": p["latent_dim"],
            "mlp_scale": p["action_mlp_scale"],
        },
        "projector": _mlp_target(model.encoder.projector, e["width"], e["latent_dim"], "projector"),
        "pred_proj": _mlp_target(model.predictor.out_projector, p["latent_dim"], p["latent_dim"], "pred_proj"),
        "frameskip": model.frameskip,
        "jlaw_transformers_names": transformers_names,
        "jlaw_action_mean": p["action_mean"],
        "jlaw_action_std": p["action_std"],
        "jlaw_pixel_mean": e["mean"],
        "jlaw_pixel_std": e["std"],
    }
    if action_convention is not None:
        cfg["jlaw_action_convention"] = str(action_convention)
    return cfg


def export_lewm(model, path, transformers_names: str = "auto", action_convention: str | None = None) -> Path:
    """Write a folder stable-worldmodel's ``load_pretrained(path)`` loads: ``weights.pt`` (a plain state dict of
    its ``LeWM``) and ``config.json`` (``lewm_config``); ``load_lewm`` reads it back.

    ``transformers_names``: the HF ViT naming of the encoder's tensors, "4" (``encoder.layer.{i}.attention.
    attention.query``), "5" (``layers.{i}.attention.q_proj``) or "auto" (the installed transformers';
    ``ViTModel.load_state_dict`` maps neither onto the other). The action statistics and the encoder's pixel
    normalisation are stored as ``jlaw_*`` keys: LeWM keeps neither (its dataset transforms do that)."""
    if transformers_names == "auto":
        transformers_names = installed_transformers_names()
    if transformers_names not in ("4", "5"):
        raise JlawError(f"transformers_names must be 4, 5 or auto, got {transformers_names!r}")
    path = Path(path)
    cfg = lewm_config(model, transformers_names, action_convention)
    state = lewm_state_dict(model)
    if transformers_names == "5":
        state = {transformers5_name(k): v for k, v in state.items()}
    path.mkdir(parents=True, exist_ok=True)
    stale = sorted(p.name for p in path.glob("*.pt") if p.name != WEIGHTS)
    if stale:
        raise JlawError(f"{path} already holds {', '.join(stale)}: a LeWM folder must hold one .pt file")
    torch.save(state, path / WEIGHTS)
    (path / CONFIG).write_text(json.dumps(cfg, indent=1))
    return path


__all__ = [
    "load_lewm",
    "export_lewm",
    "lewm_config",
    "lewm_frameskip",
    "lewm_state_dict",
    "is_lewm_checkpoint",
    "read_lewm_config",
    "resolve_lewm_weights",
    "installed_transformers_names",
    "transformers5_name",
    "translate_name",
    "translate_state_dict",
]
