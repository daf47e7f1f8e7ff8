"""Training: Phase 1 (JEPA encoder + predictor) and Phase 2 (measurement decoder against a frozen encoder).

Phase 1, ``train_jepa``: on windows of ``history + 1`` frames (spaced
``frameskip`` steps apart) every frame is encoded, the predictor predicts
each next embedding from the frames so far and its action, and

    loss = MSE(P(E(o_<=t), a_<=t), E(o_t+1)) + sigreg_weight * SIGReg(E(o))

with SIGReg applied per time step over the batch (LeWM: weight 0.09, 1024
projections, 17 knots on [0, 3]). With ``frame_features`` (N, F) (e.g. the
ground-truth pose features of every frame, NaN rows where a frame must not be
used) and ``pose_weight > 0`` a **pose-aware term** is added:
``pose_weight * MSE(E(o), g(f)) / Var(E(o))`` (the fraction of the batch's embedding variance that
``g``, a small MLP trained jointly, does not explain; scale-free, so it cannot be lowered by shrinking
the embedding), so the
embedding becomes a smooth function of what the frame's features say (where the
camera is) on top of what JEPA keeps predictable; SIGReg still keeps it spread.
Why: a pure JEPA embedding also encodes lighting and the moving distractors of
each recording, and a decoder h(x) fitted on some paths of a room then does not
transfer to others (docs/sequences.md, "h(x) transfer"). The target goes through the same encoder
with gradients (LeWM) unless ``stop_grad_target``. There is no reconstruction
term; SIGReg alone keeps the embeddings from collapsing.

Actions: ``actions[t]`` is the action taken at step t, leading from frame t
to frame t + 1 (the last action of an episode is unused). With frameskip k
the predictor's action for a step is the k raw actions concatenated
(k x A inputs, 10 for LeWM's 5 x 2). The predictor z-scores actions inside
with the statistics of the training actions, set before training and kept in
its config (so in the checkpoint); the graph passes raw actions.

Data, one of:
- plain arrays ``pixels`` (N, H, W, 3) uint8 + ``actions`` (N, A) raw actions +
  ``ep_len`` (E,) episode lengths (the HDF5 recording layout; one episode if
  omitted); windows of ``history + 1`` frames ``frameskip`` apart are sampled
  inside episodes;
- windows: ``pixels`` (W, L, H, W, 3) + ``actions`` (W, L or L-1, k*A), or ``windows=`` a mapping
  or an object with ``pixels`` / ``actions``. Their frames are taken as already
  spaced and their actions as already concatenated (k*A = the predictor's
  action_dim); sub-windows of ``history + 1`` frames are sampled inside each;
- ``batches=`` any iterable of ``{"pixels": (B, T+1, H, W, 3), "action": (B, T, k*A)}``.
A fraction of the episodes (or windows) is held out to report the predictor
against the identity baseline.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.windows import episode_window_starts, split_episodes, stack_actions
from jlaw_gtsam.models.encoder import resize_frames
from jlaw_gtsam.models.sigreg import sigreg
from jlaw_gtsam.models.world_model import WorldModel

# ---------------------------------------------------------------------------
# Configuration and history


@dataclass
class TrainConfig:
    """Phase 1 settings. ``TrainConfig.lewm()`` gives LeWM's (lr 5e-5, batch 128)."""

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 50
    cosine: bool = True  # cosine decay to 10 % of lr after the warmup
    sigreg_weight: float = 0.09
    num_projections: int = 1024
    knots: int = 17
    t_max: float = 3.0
    stop_grad_target: bool = False
    history: int | None = None  # frames of context; None: the predictor's own (1 for the MLP)
    grad_clip: float | None = 1.0
    val_fraction: float = 0.1  # episodes held out for the identity-baseline comparison
    eval_every: int = 200
    eval_windows: int = 512
    log_every: int = 10
    device: str = "auto"  # "auto": cuda when available
    num_threads: int | None = None  # torch CPU threads while training (restored after); None: leave as is
    seed: int = 0
    progress: bool = True
    pose_weight: float = 0.0  # weight of the pose-aware term (needs frame_features); 0: plain JEPA
    pose_hidden: int = 128
    augment: bool = False  # per clip: colour gain / offset and random occluding rectangles (see `augment_clips`)

    @classmethod
    def lewm(cls, **kw) -> TrainConfig:
        base = dict(lr=5e-5, batch_size=128, sigreg_weight=0.09, num_projections=1024, knots=17)
        base.update(kw)
        return cls(**base)


@dataclass
class TrainResult:
    """The trained module (trained in place, left in eval mode on ``device``) and the per-step history."""

    model: nn.Module
    history: dict[str, list[float]] = field(default_factory=dict)
    final: dict[str, float] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    pose_head: nn.Module | None = None  # g of the pose-aware term, when it was on


def resolve_device(device) -> torch.device:
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise JlawError(f"unknown device {device!r}; use 'auto', 'cpu' or 'cuda'") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise JlawError("device 'cuda' asked for, but torch sees no CUDA device")
    return dev


def progress_bar(iterable, enabled: bool, desc: str, total: int | None = None) -> Iterable:
    if not enabled:
        return iterable
    from jlaw_gtsam.core.progress import progress_bar as bar

    return bar(iterable, desc=desc, total=total)


# ---------------------------------------------------------------------------
# Arrays -> windows


def _windows_arrays(windows):
    """(pixels, actions) of a windows object (``.pixels`` / ``.actions``) or mapping."""
    if isinstance(windows, Mapping):
        pix, act = windows.get("pixels"), windows.get("actions", windows.get("action"))
    elif isinstance(windows, (tuple, list)) and len(windows) == 2:
        pix, act = windows
    else:
        pix, act = getattr(windows, "pixels", None), getattr(windows, "actions", None)
    if pix is None or act is None:
        raise JlawError("windows must provide pixels (W, L, H, W, 3) and actions (W, L or L-1, A)")
    return pix, act


def _as_episode_arrays(pixels, actions, ep_len, frameskip: int = 1):
    """Validate arrays; returns (pixels, actions, ep_len, frameskip to apply).

    Windows (W, L, H, W, 3) become W episodes of length L whose frames are
    already spaced and whose actions are already concatenated (frameskip 1 is
    applied to them).
    """
    pixels = np.asarray(pixels)
    actions = np.asarray(actions, dtype=np.float32)
    if pixels.ndim == 5:  # windows
        W, L = pixels.shape[:2]
        if actions.ndim != 3 or actions.shape[0] != W or actions.shape[1] not in (L, L - 1):
            raise JlawError(f"window actions must have shape ({W}, {L} or {L - 1}, A), got {actions.shape}")
        if actions.shape[1] == L - 1:
            actions = np.concatenate([actions, np.zeros_like(actions[:, :1])], axis=1)
        if ep_len is not None:
            raise JlawError("ep_len is not used with windows (pixels of shape (W, L, H, W, 3)); drop it")
        pixels = pixels.reshape(W * L, *pixels.shape[2:])
        actions = actions.reshape(W * L, -1)
        ep_len = np.full(W, L, dtype=np.int64)
        frameskip = 1
    if pixels.ndim != 4:
        raise JlawError(f"pixels must have shape (N, H, W, 3) or windows (W, L, H, W, 3), got {pixels.shape}")
    if actions.ndim != 2 or actions.shape[0] != pixels.shape[0]:
        raise JlawError(f"actions must have shape ({pixels.shape[0]}, A) to match pixels, got {actions.shape}")
    if not np.all(np.isfinite(actions)):
        raise JlawError("actions contain NaN or Inf")
    if ep_len is None:
        ep_len = np.array([pixels.shape[0]], dtype=np.int64)
    ep_len = np.asarray(ep_len, dtype=np.int64).reshape(-1)
    if np.any(ep_len < 0) or ep_len.sum() != pixels.shape[0]:
        raise JlawError(f"ep_len must be non-negative and sum to the {pixels.shape[0]} steps, sums to {ep_len.sum()}")
    return pixels, actions, ep_len, frameskip


def _split_episodes(ep_len: np.ndarray, val_fraction: float, rng: np.random.Generator):
    """Train / held-out episode ids; a single episode is cut in two in time."""
    if val_fraction <= 0:
        return ep_len, np.arange(len(ep_len)), np.zeros(0, dtype=np.int64)
    if len(ep_len) == 1:
        n_val = max(1, int(round(ep_len[0] * val_fraction)))
        return np.array([ep_len[0] - n_val, n_val]), np.array([0]), np.array([1])
    split = split_episodes(len(ep_len), (1.0 - val_fraction, val_fraction, 0.0), seed=int(rng.integers(2**31)))
    return ep_len, split.train, split.val


class _Clips:
    """Random windows of ``history + 1`` frames, ``frameskip`` apart, from arrays."""

    def __init__(self, pixels, actions, ep_len, episodes, history, frameskip):
        self.pixels, self.actions = pixels, actions
        self.history, self.frameskip = history, frameskip
        self.starts = episode_window_starts(ep_len, episodes, history + 1, frameskip)

    def __len__(self):
        return len(self.starts)

    def get(self, starts: np.ndarray):
        frames = starts[:, None] + self.frameskip * np.arange(self.history + 1)[None]
        pix = self.pixels[frames]  # (B, T+1, H, W, 3)
        act = stack_actions(self.actions, starts, self.history, self.frameskip)
        return pix, act


def _batch_tensors(batch, device):
    if not isinstance(batch, Mapping) or "pixels" not in batch:
        raise JlawError("each batch must be a mapping with 'pixels' (B, T+1, H, W, 3) and 'action' (B, T, A)")
    act = batch.get("action", batch.get("actions"))
    if act is None:
        raise JlawError("a batch has no 'action' entry")
    pix = torch.as_tensor(
        np.asarray(batch["pixels"]) if not isinstance(batch["pixels"], torch.Tensor) else batch["pixels"]
    )
    act = torch.as_tensor(act, dtype=torch.float32)
    if pix.ndim != 5 or act.ndim != 3 or act.shape[0] != pix.shape[0] or act.shape[1] != pix.shape[1] - 1:
        raise JlawError(
            f"batch pixels must be (B, T+1, H, W, 3) and action (B, T, A); got "
            f"{tuple(pix.shape)} and {tuple(act.shape)}"
        )
    return pix.to(device), act.to(device)


# ---------------------------------------------------------------------------
# One JEPA step


def augment_clips(pix: torch.Tensor, generator: torch.Generator, max_boxes: int = 2) -> torch.Tensor:
    """(B, T+1, H, W, 3) uint8 -> float in [0, 1], the same change on every frame of a clip: a colour gain
    (0.6-1.4 overall, +-15 % per channel) and offset (+-0.08), and 0-``max_boxes`` rectangles (10-45 % of each
    side) filled with one random colour. Why: recordings of one room differ in lighting and in the objects that
    move through the view; an encoder that has seen those changes on its training clips keeps them out of what
    it says about the view (docs/sequences.md, "h(x) transfer")."""
    B, T1, H, W, _ = pix.shape
    g = generator
    x = pix.float() / 255.0
    gain = (0.6 + 0.8 * torch.rand(B, 1, 1, 1, 1, generator=g)) * (0.85 + 0.3 * torch.rand(B, 1, 1, 1, 3, generator=g))
    x = x * gain + 0.16 * (torch.rand(B, 1, 1, 1, 1, generator=g) - 0.5)
    rows, cols = torch.arange(H).view(1, H, 1), torch.arange(W).view(1, 1, W)
    for _ in range(max_boxes):
        on = torch.rand(B, generator=g) < 0.5
        h = (H * (0.1 + 0.35 * torch.rand(B, generator=g))).long().clamp(min=1)
        w = (W * (0.1 + 0.35 * torch.rand(B, generator=g))).long().clamp(min=1)
        r0 = (torch.rand(B, generator=g) * (H - h + 1)).long()
        c0 = (torch.rand(B, generator=g) * (W - w + 1)).long()
        inside = (
            (rows >= r0.view(B, 1, 1))
            & (rows < (r0 + h).view(B, 1, 1))
            & (cols >= c0.view(B, 1, 1))
            & (cols < (c0 + w).view(B, 1, 1))
            & on.view(B, 1, 1)
        )  # (B, H, W)
        colour = torch.rand(B, 1, 1, 1, 3, generator=g)
        x = torch.where(inside.view(B, 1, H, W, 1), colour, x)
    return x.clamp(0.0, 1.0)


def jepa_losses(
    model: WorldModel,
    pix: torch.Tensor,
    act: torch.Tensor,
    cfg: TrainConfig,
    generator: torch.Generator | None = None,
    pose: tuple[nn.Module, torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """Prediction MSE, SIGReg and total loss for one batch (B, T+1, ...) of frames and (B, T, A) actions;
    ``pose``: (g, features (B, T+1, F) with NaN rows to skip) adds the pose-aware term."""
    B, T1 = pix.shape[:2]
    emb = model.encoder(pix.reshape(B * T1, *pix.shape[2:])).reshape(B, T1, -1)
    target = emb[:, 1:].detach() if cfg.stop_grad_target else emb[:, 1:]
    pred = model.predictor.forward_sequence(emb[:, :-1], act)
    pred_loss = F.mse_loss(pred, target)
    reg = sigreg(emb.transpose(0, 1), cfg.num_projections, cfg.knots, cfg.t_max, generator)
    out = {
        "loss": pred_loss + cfg.sigreg_weight * reg,
        "pred_loss": pred_loss,
        "sigreg": reg,
        "identity_loss": F.mse_loss(emb[:, :-1], emb[:, 1:]),
        "emb_std": emb.detach().std(dim=0).mean(),
    }
    if pose is not None:
        head, feats = pose
        f = feats.reshape(B * T1, -1)
        use = torch.isfinite(f).all(dim=1)
        if int(use.sum()) >= 2:
            e = emb.reshape(B * T1, -1)[use]
            # the unexplained fraction of the embedding's variance: shrinking the embedding does not lower it
            pose_loss = F.mse_loss(e, head(f[use])) / (e.var(dim=0).mean() + 1e-6)
        else:
            pose_loss = emb.sum() * 0.0
        out["loss"] = out["loss"] + cfg.pose_weight * pose_loss
        out["pose_loss"] = pose_loss
    return out


def _check_action_dim(model: WorldModel, actions: np.ndarray, k: int):
    if actions.shape[1] * k != model.action_dim:
        if k == 1 and model.frameskip > 1:
            raise JlawError(
                f"window actions have {actions.shape[1]} dims; the predictor expects {model.action_dim} "
                f"(frameskip {model.frameskip} x {model.action_dim // model.frameskip}, concatenated)"
            )
        raise JlawError(
            f"actions have {actions.shape[1]} dims; with frameskip {k} the predictor expects {model.action_dim // k}"
        )


def _set_action_stats(model: WorldModel, actions: np.ndarray, frameskip: int):
    mean = actions.mean(axis=0)
    std = actions.std(axis=0)
    std = np.where(std < 1e-8, 1.0, std)  # constant actions: leave them unscaled
    model.predictor.set_action_stats(np.tile(mean, frameskip), np.tile(std, frameskip))


@torch.no_grad()
def evaluate_jepa(
    model: WorldModel,
    pixels=None,
    actions=None,
    ep_len=None,
    *,
    windows=None,
    max_windows: int = 512,
    batch_size: int = 128,
    seed: int = 0,
    num_projections: int = 1024,
) -> dict[str, float]:
    """Held-out metrics in eval mode: prediction MSE, identity baseline MSE(E(o_t), E(o_t+1)), embedding std, SIGReg.

    ``pred_mse`` uses the predictor's full history (as trained); ``transition_mse``
    is the one-step P(z, a) the graph uses (history 1).
    """
    if windows is not None and not isinstance(windows, _Clips):
        pixels, actions = _windows_arrays(windows)
        windows = None
    if windows is None:
        pixels, actions, ep_len, k = _as_episode_arrays(pixels, actions, ep_len, model.frameskip)
        _check_action_dim(model, actions, k)
        windows = _Clips(
            resize_frames(pixels, model.encoder.image_size), actions, ep_len, np.arange(len(ep_len)), model.history, k
        )
    if len(windows) == 0:
        raise JlawError("no complete window to evaluate on (episodes shorter than history x frameskip + 1)")
    rng = np.random.default_rng(seed)
    starts = (
        windows.starts
        if len(windows) <= max_windows
        else np.sort(rng.choice(windows.starts, max_windows, replace=False))
    )
    was = model.training
    model.eval()
    dev = next(model.parameters()).device
    step = model.transition()
    sums = {"pred_mse": 0.0, "identity_mse": 0.0, "transition_mse": 0.0}
    embs = []
    n = 0
    try:
        for i in range(0, len(starts), batch_size):
            pix, act = windows.get(starts[i : i + batch_size])
            pix, act = torch.from_numpy(pix).to(dev), torch.from_numpy(act).to(dev)
            B, T1 = pix.shape[:2]
            emb = model.encoder(pix.reshape(B * T1, *pix.shape[2:])).reshape(B, T1, -1)
            pred = model.predictor.forward_sequence(emb[:, :-1], act)
            one = step(emb[:, 0], act[:, 0])
            sums["pred_mse"] += float(((pred - emb[:, 1:]) ** 2).mean()) * B
            sums["identity_mse"] += float(((emb[:, :-1] - emb[:, 1:]) ** 2).mean()) * B
            sums["transition_mse"] += float(((one - emb[:, 1]) ** 2).mean()) * B
            embs.append(emb[:, 0].cpu())
            n += B
    finally:
        model.train(was)
    out = {k: v / n for k, v in sums.items()}
    allz = torch.cat(embs)
    out["emb_std"] = float(allz.std(dim=0).mean())
    out["sigreg"] = (
        float(sigreg(allz, num_projections, generator=torch.Generator().manual_seed(seed)))
        if len(allz) > 1
        else float("nan")
    )
    out["windows"] = float(n)
    return out


# ---------------------------------------------------------------------------
# Phase 1


def train_jepa(
    model: WorldModel,
    pixels=None,
    actions=None,
    ep_len=None,
    *,
    windows=None,
    batches: Iterable[Mapping[str, Any]] | None = None,
    action_stats=None,
    config: TrainConfig | None = None,
    frame_features=None,
    **overrides,
) -> TrainResult:
    """Train encoder and predictor jointly (JEPA + SIGReg); see the module docstring.

    ``config`` fields can also be given as keywords (``steps=300``). Returns a
    ``TrainResult`` whose ``history`` holds, every ``log_every`` steps, ``step``,
    ``loss``, ``pred_loss``, ``sigreg``, ``identity_loss`` and ``emb_std`` (the
    mean over dimensions of the batch std of the embeddings), and every
    ``eval_every`` steps ``val_step``, ``val_pred_mse``, ``val_identity_mse``,
    ``val_emb_std``; ``final`` the last held-out metrics and the speed. ``frame_features`` (N, F), with
    ``pose_weight > 0``: the pose-aware term (plain arrays only; ``pose_loss`` in the history).
    """
    cfg = config or TrainConfig()
    if overrides:
        unknown = sorted(k for k in overrides if not hasattr(cfg, k))
        if unknown:
            raise JlawError(f"unknown training option(s) {unknown}")
        cfg = TrainConfig(**{**asdict(cfg), **overrides})
    if not isinstance(model, WorldModel):
        raise JlawError(f"train_jepa takes a WorldModel (see build_world_model), got {type(model).__name__}")
    if cfg.steps < 1 or cfg.batch_size < 2:
        raise JlawError(
            f"steps must be >= 1 and batch_size >= 2 (SIGReg needs a batch), got {cfg.steps}, {cfg.batch_size}"
        )
    history = int(cfg.history or model.history)
    if history > model.history:
        raise JlawError(f"history {history} exceeds the predictor's {model.history}")
    if cfg.pose_weight < 0 or not math.isfinite(cfg.pose_weight):
        raise JlawError(f"pose_weight must be a non-negative number, got {cfg.pose_weight}")
    if cfg.pose_weight > 0:
        if frame_features is None or pixels is None:
            raise JlawError("pose_weight > 0 needs frame_features (N, F) beside plain pixel arrays")
        frame_features = np.asarray(frame_features, dtype=np.float32)
        n = np.asarray(pixels).shape[0] if np.asarray(pixels).ndim == 4 else -1
        if frame_features.ndim != 2 or frame_features.shape[0] != n:
            raise JlawError(f"frame_features must have shape ({n}, F) to match pixels, got {frame_features.shape}")
        if not np.isfinite(frame_features).all(axis=1).any():
            raise JlawError("frame_features has no finite row: the pose-aware term would see no frame")
    else:
        frame_features = None
    device = resolve_device(cfg.device)
    with torch_threads(cfg.num_threads):
        return _train_jepa(
            model, pixels, actions, ep_len, windows, batches, action_stats, cfg, history, device, frame_features
        )


class torch_threads:
    """Set torch's CPU thread count for a block, back to the caller's after it (tiny models run faster on one
    thread on a busy machine; inference passes faster on more); ``n`` falsy: leave it."""

    def __init__(self, n):
        self.n, self.old = n, None

    def __enter__(self):
        if self.n:
            self.old = torch.get_num_threads()
            torch.set_num_threads(int(self.n))

    def __exit__(self, *exc):
        if self.old:
            torch.set_num_threads(self.old)


def _pose_head(features: np.ndarray, latent_dim: int, hidden: int) -> nn.Module:
    """g of the pose-aware term: an MLP on the z-scored features of the rows that may be used."""
    from jlaw_gtsam.models.predictor import build_decoder

    ok = features[np.isfinite(features).all(axis=1)]
    std = ok.std(axis=0)
    return build_decoder(
        kind="mlp_decoder",
        input_dim=features.shape[1],
        latent_dim=latent_dim,
        hidden=hidden,
        depth=2,
        input_mean=ok.mean(axis=0),
        input_std=np.where(std < 1e-8, 1.0, std),
    )


def _train_jepa(
    model, pixels, actions, ep_len, windows, batches, action_stats, cfg, history, device, frame_features=None
) -> TrainResult:
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    train_w = val_w = None
    if windows is not None:
        if pixels is not None or batches is not None:
            raise JlawError("give one of pixels + actions, windows, or batches")
        pixels, actions = _windows_arrays(windows)
    if batches is None:
        if pixels is None or actions is None:
            raise JlawError("give pixels and actions (arrays), windows, or batches (an iterable of dicts)")
        pixels, actions, ep_len, k = _as_episode_arrays(pixels, actions, ep_len, model.frameskip)
        _check_action_dim(model, actions, k)
        pixels = resize_frames(pixels, model.encoder.image_size)
        split_len, tr_eps, va_eps = _split_episodes(ep_len, cfg.val_fraction, rng)
        train_w = _Clips(pixels, actions, split_len, tr_eps, history, k)
        val_w = _Clips(pixels, actions, split_len, va_eps, history, k) if len(va_eps) else None
        if val_w is not None and len(val_w) == 0:
            val_w = None
        if len(train_w) == 0:
            raise JlawError(
                f"no training window: every episode is shorter than history x frameskip + 1 = {history * k + 1} steps"
            )
        offsets = np.concatenate([[0], np.cumsum(split_len)[:-1]])
        tr_rows = np.concatenate([np.arange(offsets[e], offsets[e] + split_len[e]) for e in tr_eps])
        if action_stats is None:
            _set_action_stats(model, actions[tr_rows], k)
        source = None
    else:
        source = iter(batches)
    if action_stats is not None:
        model.predictor.set_action_stats(*action_stats)

    model.to(device).train()
    params = list(model.parameters())
    head = feats_t = None
    if frame_features is not None:
        head = _pose_head(frame_features, model.encoder.latent_dim, cfg.pose_hidden).to(device).train()
        params += list(head.parameters())
        feats_t = torch.from_numpy(frame_features).to(device)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    def lr_at(step):
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if not cfg.cosine:
            return 1.0
        frac = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    hist: dict[str, list[float]] = {
        k_: []
        for k_ in (
            "step",
            "loss",
            "pred_loss",
            "sigreg",
            "identity_loss",
            "emb_std",
            "pose_loss",
            "val_step",
            "val_pred_mse",
            "val_identity_mse",
            "val_emb_std",
        )
    }
    acc: dict[str, float] = {}
    n_acc = 0
    samples = 0
    first_stats_pending = batches is not None and action_stats is None
    t0 = time.perf_counter()
    bar = progress_bar(range(cfg.steps), cfg.progress, "jepa", cfg.steps)
    done = 0
    for step in bar:
        pose = None
        if source is None:
            starts = rng.choice(train_w.starts, cfg.batch_size, replace=True)
            pix_np, act_np = train_w.get(starts)
            pix_t = torch.from_numpy(pix_np)
            if cfg.augment:
                pix_t = augment_clips(pix_t, gen)
            pix, act = pix_t.to(device), torch.from_numpy(act_np).to(device)
            if head is not None:
                frames = torch.from_numpy(starts[:, None] + train_w.frameskip * np.arange(history + 1)[None])
                pose = (head, feats_t[frames.to(device)])
        else:
            try:
                pix, act = _batch_tensors(next(source), device)
            except StopIteration:
                break
            if first_stats_pending:  # z-score with the statistics of the first batch
                flat = act.reshape(-1, act.shape[-1]).double().cpu().numpy()
                std = np.where(flat.std(0) < 1e-8, 1.0, flat.std(0))
                model.predictor.set_action_stats(flat.mean(0), std)
                first_stats_pending = False
        losses = jepa_losses(model, pix, act, cfg, gen, pose)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if cfg.grad_clip:
            nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        done = step + 1
        samples += pix.shape[0]
        for key, v in losses.items():
            acc[key] = acc.get(key, 0.0) + float(v.detach())
        n_acc += 1
        loss = float(losses["loss"].detach())
        if not math.isfinite(loss):
            raise JlawError(
                f"training diverged at step {step}: loss is {loss} (lower TrainConfig.lr or raise batch_size; "
                "`jlaw train pusht`: try another --seed or --batch-size)"
            )
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            hist["step"].append(step + 1)
            for key in ("loss", "pred_loss", "sigreg", "identity_loss", "emb_std", "pose_loss"):
                if key in acc:
                    hist[key].append(acc[key] / n_acc)
            if cfg.progress and hasattr(bar, "set_postfix"):
                bar.set_postfix(
                    loss=f"{hist['loss'][-1]:.4f}",
                    pred=f"{hist['pred_loss'][-1]:.4f}",
                    sig=f"{hist['sigreg'][-1]:.3f}",
                    std=f"{hist['emb_std'][-1]:.3f}",
                )
            acc, n_acc = {}, 0
        if val_w is not None and ((step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps):
            m = evaluate_jepa(model, windows=val_w, max_windows=cfg.eval_windows, seed=cfg.seed)
            hist["val_step"].append(step + 1)
            hist["val_pred_mse"].append(m["pred_mse"])
            hist["val_identity_mse"].append(m["identity_mse"])
            hist["val_emb_std"].append(m["emb_std"])
    seconds = time.perf_counter() - t0
    if done == 0:
        raise JlawError("no training batch: the batches iterable was empty")
    if n_acc:  # an iterator that ran out between log points
        hist["step"].append(done)
        for key in ("loss", "pred_loss", "sigreg", "identity_loss", "emb_std", "pose_loss"):
            if key in acc:
                hist[key].append(acc[key] / n_acc)
    model.eval()
    final = {"steps": float(done), "seconds": seconds, "samples_per_s": samples / max(seconds, 1e-9)}
    if val_w is not None:
        final.update(
            {
                f"val_{key}": v
                for key, v in evaluate_jepa(model, windows=val_w, max_windows=cfg.eval_windows, seed=cfg.seed).items()
            }
        )
    if head is not None:
        head.eval()
    return TrainResult(model, hist, final, asdict(cfg), head)


__all__ = [
    "torch_threads",
    "TrainConfig",
    "TrainResult",
    "train_jepa",
    "evaluate_jepa",
    "jepa_losses",
    "resolve_device",
    "progress_bar",
]
