"""Checkpoints: a directory with ``config.json`` and ``weights.safetensors``; loading never unpickles.

Layout::

    ckpt/
      config.json           {"format": "jlaw-checkpoint", "version": 1,
                             "components": {"encoder": {"kind": "cnn", ...},
                                            "predictor": {"kind": "mlp", ...,
                                                          "action_mean": [...], "action_std": [...]},
                                            "decoder": {...}},
                             "dtypes": {"encoder": "float32", ...},
                             "frameskip": 1,
                             "tensors": {"encoder.convs.0.weight": [16, 3, 4, 4], ...},
                             "meta": {...}}
      weights.safetensors   every component's state dict, names prefixed "<component>."

The normalisation statistics (action z-scoring of the predictor, measurement
z-scoring of a decoder) are part of each component's config. Loading builds
each component from its config, then checks the file's tensors against the
built model: a missing tensor, an unexpected tensor or a shape that does not
match the config raises ``JlawError`` naming the tensor (and both shapes).
The weights are read with ``safetensors`` (a plain tensor format that cannot
hold code); a file that is not safetensors, a pickle in particular, is
refused without being unpickled. ``safe_torch_load`` is the only door to
``torch.load`` and always passes ``weights_only=True``.

Saving is atomic: everything is written into a temporary sibling directory,
which is then renamed into place (an existing checkpoint is replaced only
after the new one is complete; any other existing directory is left alone).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import struct
import uuid
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import write_error
from jlaw_gtsam.models.encoder import ENCODERS, build_encoder
from jlaw_gtsam.models.predictor import DECODERS, PREDICTORS, SingleStepPredictor, build_decoder, build_predictor
from jlaw_gtsam.models.world_model import WorldModel

FORMAT = "jlaw-checkpoint"
VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "weights.safetensors"

_DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float16, "bfloat16": torch.bfloat16}


# ---------------------------------------------------------------------------
# torch.load, safely


def safe_torch_load(path, map_location="cpu") -> Any:
    """``torch.load(path, weights_only=True)``: tensors and plain containers only; anything else is refused unrun."""
    path = Path(path)
    if not path.is_file():
        raise JlawError(f"no file {path}")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*pickle protocol.*")  # the refusal below says enough
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise JlawError(
            f"refusing to load {path}: it holds Python objects other than tensors, which could run "
            f"code when unpickled ({first[:200]})"
        ) from None
    except (RuntimeError, EOFError, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise JlawError(f"cannot read {path} as a torch tensor file: {first[:200]}") from None


# ---------------------------------------------------------------------------
# safetensors reading with clear refusals


def _sniff(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:2] == b"PK":
        return "a zip archive (torch.save format, which unpickles on load)"
    if head[:1] == b"\x80" or head[:1] in (b"(", b"c", b"]", b"}"):
        return "a Python pickle"
    return "a file of unknown format"


def read_safetensors(path) -> dict[str, torch.Tensor]:
    """All tensors of a safetensors file (CPU); anything that is not safetensors is refused, never unpickled."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise JlawError(f"no weights file {path}")
    size = path.stat().st_size
    with open(path, "rb") as f:
        raw = f.read(8)
        ok = len(raw) == 8
        if ok:
            (n,) = struct.unpack("<Q", raw)
            ok = 2 <= n <= min(size - 8, 100_000_000)
            if ok:
                first = f.read(1)
                ok = first == b"{"
    if not ok:
        raise JlawError(
            f"refusing to load {path}: it is {_sniff(path)}, not a safetensors file (checkpoints are never unpickled)"
        )
    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise JlawError(f"{path} is not a valid safetensors file: {exc}") from None


# ---------------------------------------------------------------------------
# Components


def _role_of(kind: str) -> str:
    if kind in ENCODERS:
        return "encoder"
    if kind in PREDICTORS:
        return "predictor"
    if kind in DECODERS:
        return "decoder"
    raise JlawError(f"unknown component kind {kind!r}; known: {sorted([*ENCODERS, *PREDICTORS, *DECODERS])}")


def build_component(cfg: Mapping[str, Any], name: str = "component") -> nn.Module:
    if not isinstance(cfg, Mapping) or "kind" not in cfg:
        raise JlawError(f"config of {name!r} must be an object with a 'kind'")
    role = _role_of(cfg["kind"])
    builder = {"encoder": build_encoder, "predictor": build_predictor, "decoder": build_decoder}[role]
    return builder(dict(cfg))


def _components_of(model) -> tuple[dict[str, nn.Module], dict[str, Any]]:
    extra: dict[str, Any] = {}
    if isinstance(model, WorldModel):
        comps = {"encoder": model.encoder, "predictor": model.predictor}
        extra["frameskip"] = model.frameskip
    elif isinstance(model, Mapping):
        comps = {}
        for name, mod in model.items():
            if mod is None:
                continue
            if isinstance(mod, WorldModel):
                raise JlawError(f"component {name!r} is a WorldModel; pass it alone or as encoder= / predictor=")
            comps[str(name)] = mod
    elif isinstance(model, nn.Module):
        kind = model.config().get("kind", "?") if callable(getattr(model, "config", None)) else None
        comps = {_role_of(kind) if kind else "model": model}
    else:
        raise JlawError(f"cannot save a {type(model).__name__}; give a WorldModel, a module or a dict of modules")
    if not comps:
        raise JlawError("nothing to save: no components")
    comps = {n: (m.model if isinstance(m, SingleStepPredictor) else m) for n, m in comps.items()}
    for name, mod in comps.items():
        if "." in name or not name:
            raise JlawError(f"component name {name!r} must be non-empty and contain no '.'")
        if not isinstance(mod, nn.Module) or not callable(getattr(mod, "config", None)):
            raise JlawError(
                f"cannot save component {name!r}: a {type(mod).__name__} has no config(); only the "
                f"networks of jlaw_gtsam.models (encoder, predictor, decoder) can be saved"
            )
    return comps, extra


def _dtype_of(mod: nn.Module) -> str:
    for p in mod.parameters():
        if p.is_floating_point():
            return str(p.dtype).replace("torch.", "")
    return "float32"


# ---------------------------------------------------------------------------
# Save


def save_checkpoint(
    path, model, meta: Mapping[str, Any] | None = None, overwrite: bool = True, frameskip: int | None = None
) -> Path:
    """Write ``model`` (a WorldModel, one network, or a dict name -> network) as a checkpoint directory.

    ``frameskip``: written at the top level of ``config.json`` (a WorldModel's own is written anyway), where
    ``Checkpoint.frameskip`` looks first.

    Returns the path. An existing checkpoint directory at ``path`` is replaced
    atomically when ``overwrite``; a non-checkpoint directory or file there is
    never touched (``JlawError``).
    """
    from safetensors.torch import save_file

    path = Path(path)
    comps, extra = _components_of(model)
    if frameskip is not None:
        if isinstance(frameskip, bool) or int(frameskip) != frameskip or int(frameskip) < 1:
            raise JlawError(f"frameskip must be an integer >= 1, got {frameskip!r}")
        extra["frameskip"] = int(frameskip)
    config: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "components": {n: m.config() for n, m in comps.items()},
        "dtypes": {n: _dtype_of(m) for n, m in comps.items()},
        **extra,
    }
    tensors: dict[str, torch.Tensor] = {}
    for name, mod in comps.items():
        for key, t in mod.state_dict().items():
            tensors[f"{name}.{key}"] = t.detach().to("cpu").contiguous().clone()
    config["tensors"] = {k: list(v.shape) for k, v in tensors.items()}
    config["meta"] = dict(meta or {})
    try:
        text = json.dumps(config, indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise JlawError(f"checkpoint config is not JSON-serialisable (meta must hold plain values): {exc}") from None

    if path.exists():
        if not overwrite:
            raise JlawError(f"{path} exists; pass overwrite=True to replace it")
        if not is_checkpoint_dir(path):
            raise JlawError(f"{path} exists and is not a jlaw checkpoint directory; not replacing it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir()
        save_file(tensors, str(tmp / WEIGHTS_NAME), metadata={"format": FORMAT})
        with open(tmp / CONFIG_NAME, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        with open(tmp / WEIGHTS_NAME, "rb") as f:
            os.fsync(f.fileno())
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        err = write_error(exc, path)  # a full disk: one line naming the checkpoint, not safetensors' error
        if err is not None:
            raise err from None
        raise
    return path


def is_checkpoint_dir(path) -> bool:
    """Whether ``path`` is a jlaw checkpoint directory (or an empty directory), which `save_checkpoint` may
    replace."""
    path = Path(path)
    if not path.is_dir():
        return False
    if not any(path.iterdir()):
        return True
    try:
        cfg = json.loads((path / CONFIG_NAME).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and cfg.get("format") == FORMAT


# ---------------------------------------------------------------------------
# Load


@dataclass
class Checkpoint:
    """What ``load_checkpoint`` returns: the networks by component name, the config and the user's meta."""

    components: dict[str, nn.Module]
    config: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def __getitem__(self, name: str) -> nn.Module:
        if name not in self.components:
            raise JlawError(f"checkpoint {self.path} has no component {name!r}; it has {sorted(self.components)}")
        return self.components[name]

    @property
    def encoder(self) -> nn.Module:
        return self["encoder"]

    @property
    def predictor(self) -> nn.Module:
        return self["predictor"]

    @property
    def decoder(self) -> nn.Module:
        return self["decoder"]

    @property
    def frameskip(self) -> int:
        """Raw steps per model step, from the first of: the config's ``frameskip`` (written by `save_checkpoint`
        for a WorldModel or with ``frameskip=``), the meta's (``jlaw train pusht`` keeps it there), the meta's
        ``train`` record; 1 when none has one."""
        train = self.meta.get("train") if isinstance(self.meta.get("train"), Mapping) else {}
        for where, source in (("config", self.config), ("meta", self.meta), ("meta.train", train)):
            if "frameskip" in source:
                value = source["frameskip"]
                if (
                    isinstance(value, bool)
                    or not isinstance(value, (int, float))
                    or int(value) != value
                    or int(value) < 1
                ):
                    raise JlawError(f"checkpoint {self.path}: {where} frameskip must be an integer >= 1, got {value!r}")
                return int(value)
        return 1

    def world_model(self) -> WorldModel:
        return WorldModel(self.encoder, self.predictor, self.frameskip)


def _read_config(path: Path) -> dict[str, Any]:
    cfg_path = path / CONFIG_NAME
    if not cfg_path.is_file():
        raise JlawError(f"{path} has no {CONFIG_NAME}")
    try:
        cfg = json.loads(cfg_path.read_text())
    except ValueError as exc:
        raise JlawError(f"{cfg_path} is not valid JSON: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise JlawError(f"cannot read {cfg_path}: {exc}") from None
    if not isinstance(cfg, dict):
        raise JlawError(f"{cfg_path} must hold a JSON object")
    if cfg.get("format") != FORMAT:
        raise JlawError(
            f"{cfg_path} is not a jlaw checkpoint config (format {cfg.get('format')!r}); "
            f"a LeWM / stable-worldmodel checkpoint needs a *.pt beside it (then `jlaw smooth --checkpoint` "
            f"and jlaw_gtsam.models.lewm.load_lewm read it)"
        )
    if cfg.get("version") != VERSION:
        raise JlawError(f"{cfg_path} has checkpoint version {cfg.get('version')!r}; this code reads {VERSION}")
    comps = cfg.get("components")
    if not isinstance(comps, dict) or not comps:
        raise JlawError(f"{cfg_path} lists no components")
    return cfg


def check_state(
    expected: Mapping[str, Any], found: Mapping[str, Any], source: str, implied_by: str = "the config"
) -> None:
    """Raise JlawError naming every missing / unexpected tensor and the first shape mismatches.

    Both mappings go from tensor name to a tensor or a shape.
    """
    expected = {k: _shape(v) for k, v in expected.items()}
    found = {k: _shape(v) for k, v in found.items()}
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    problems = []
    if missing:
        problems.append(f"missing tensor(s) {_names(missing)}")
    if unexpected:
        problems.append(f"unexpected tensor(s) {_names(unexpected)}")
    bad = [(k, found[k], expected[k]) for k in sorted(set(expected) & set(found)) if found[k] != expected[k]]
    for k, got, want in bad[:3]:
        problems.append(f"tensor {k!r} has shape {got} in {source} but {implied_by} implies {want}")
    if len(bad) > 3:
        problems.append(f"and {len(bad) - 3} more shape mismatches")
    if problems:
        raise JlawError(f"{source} does not match {implied_by}: " + "; ".join(problems))


def _shape(v) -> tuple:
    if isinstance(v, torch.Tensor):
        return tuple(v.shape)
    try:
        return tuple(int(d) for d in v)
    except (TypeError, ValueError):
        return ("?",)


def _names(names: list[str], limit: int = 6) -> str:
    shown = ", ".join(repr(n) for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def load_checkpoint(path, device="cpu") -> Checkpoint:
    """Rebuild every component from ``config.json`` and load ``weights.safetensors`` into it (eval mode)."""
    path = Path(path)
    if path.is_file():
        raise JlawError(f"{path} is a file; a checkpoint is a directory with {CONFIG_NAME} and {WEIGHTS_NAME}")
    if not path.is_dir():
        raise JlawError(f"no checkpoint directory {path}")
    cfg = _read_config(path)
    if not (path / WEIGHTS_NAME).exists():
        others = sorted(p.name for p in path.iterdir() if p.suffix in (".pt", ".pth", ".pkl", ".bin"))
        hint = f" (found {others}: jlaw checkpoints are never unpickled)" if others else ""
        raise JlawError(f"{path} has no {WEIGHTS_NAME}{hint}")
    comps: dict[str, nn.Module] = {}
    for name, ccfg in cfg["components"].items():
        comps[name] = build_component(ccfg, name)
        dt = cfg.get("dtypes", {}).get(name, "float32")
        if dt not in _DTYPES:
            raise JlawError(f"component {name!r} has unknown dtype {dt!r}")
        comps[name].to(_DTYPES[dt])
    expected = {f"{n}.{k}": v.shape for n, m in comps.items() for k, v in m.state_dict().items()}
    manifest = cfg.get("tensors")
    found = read_safetensors(path / WEIGHTS_NAME)
    if isinstance(manifest, dict):
        check_state(expected, manifest, f"the tensor list in {CONFIG_NAME}", "the component configs")
    check_state(expected, found, str(path / WEIGHTS_NAME))
    dtypes = {f"{n}.{k}": v.dtype for n, m in comps.items() for k, v in m.state_dict().items()}
    for k in sorted(found):  # load_state_dict would cast silently (an int32 tensor of rounded weights, say)
        if found[k].dtype != dtypes[k]:
            got, want = (str(d).replace("torch.", "") for d in (found[k].dtype, dtypes[k]))
            raise JlawError(f"{path / WEIGHTS_NAME}: tensor {k!r} is {got}, the config implies {want}")
    for name, mod in comps.items():
        prefix = name + "."
        state = {k[len(prefix) :]: v for k, v in found.items() if k.startswith(prefix)}
        mod.load_state_dict(state, strict=True)
        mod.to(device).eval()
    return Checkpoint(comps, cfg, dict(cfg.get("meta") or {}), path)


def load_world_model(path, device="cpu") -> WorldModel:
    """The WorldModel (encoder + predictor) of a checkpoint."""
    return load_checkpoint(path, device).world_model()


def state_digest(module: nn.Module) -> str:
    """The first 16 hex digits of the sha256 of ``module``'s state dict (names and values, in name order).

    Why: two checkpoints' components are the same network exactly when these agree, which is what tells a
    predictor trained on another encoder's latents (a refit's latent cache, an ensemble's members) apart."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


__all__ = [
    "save_checkpoint",
    "state_digest",
    "load_checkpoint",
    "load_world_model",
    "Checkpoint",
    "safe_torch_load",
    "read_safetensors",
    "check_state",
    "build_component",
    "is_checkpoint_dir",
    "FORMAT",
    "VERSION",
]
