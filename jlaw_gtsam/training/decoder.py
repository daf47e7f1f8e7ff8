"""Phase 2: a measurement decoder h(s) fitted against the frozen encoder's embeddings, h(s_t) ~ E(o_t)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.predictor import MLPDecoder, build_decoder
from jlaw_gtsam.training.jepa import TrainResult, progress_bar, resolve_device


@dataclass
class DecoderConfig:
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 128
    depth: int = 2
    val_fraction: float = 0.1
    log_every: int = 50
    device: str = "auto"
    seed: int = 0
    progress: bool = True


def train_decoder(
    encoder_frozen: nn.Module | None,
    measurements,
    pixels=None,
    *,
    targets=None,
    decoder: nn.Module | None = None,
    mask=None,
    config: DecoderConfig | None = None,
    **overrides,
) -> TrainResult:
    """Phase 2: fit h(s) so that h(s_t) ~ E(o_t) with the encoder frozen (never updated).

    ``measurements`` (N, S) (proprioception, pose features); ``pixels`` (N, H, W, 3)
    are encoded once in eval mode (or pass ``targets`` (N, D) already encoded).
    ``decoder`` defaults to an ``MLPDecoder`` whose input z-scoring uses the
    statistics of the training measurements (kept in its config). ``mask``
    (N,) bool selects the rows to fit. Returns a ``TrainResult`` with history
    ``step``, ``train_mse`` and ``val_step``, ``val_mse``.
    """
    cfg = config or DecoderConfig()
    if overrides:
        unknown = sorted(k for k in overrides if not hasattr(cfg, k))
        if unknown:
            raise JlawError(f"unknown decoder training option(s) {unknown}")
        cfg = DecoderConfig(**{**asdict(cfg), **overrides})
    s = np.asarray(measurements, dtype=np.float32)
    if s.ndim == 1:
        s = s[:, None]
    if not np.all(np.isfinite(s)):
        raise JlawError("measurements contain NaN or Inf (mask those rows out with mask=)")
    if targets is None:
        if encoder_frozen is None or pixels is None:
            raise JlawError("give the frozen encoder and pixels, or targets (N, D)")
        if len(pixels) != len(s):
            raise JlawError(f"{len(pixels)} images but {len(s)} measurements")
        z = encode(encoder_frozen, pixels).astype(np.float32)
    else:
        z = np.asarray(targets, dtype=np.float32)
        if z.ndim != 2 or len(z) != len(s):
            raise JlawError(f"targets must have shape ({len(s)}, D), got {z.shape}")
    rows = np.arange(len(s))
    if mask is not None:
        mask = np.asarray(mask, dtype=bool).reshape(-1)
        if mask.shape != (len(s),):
            raise JlawError(f"mask must have shape ({len(s)},), got {mask.shape}")
        rows = rows[mask]
    if len(rows) < 2:
        raise JlawError(f"need at least 2 rows to fit the decoder, got {len(rows)}")
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    perm = rng.permutation(rows)
    n_val = int(round(len(perm) * cfg.val_fraction)) if cfg.val_fraction > 0 and len(perm) >= 10 else 0
    val_rows, tr_rows = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    if decoder is None:
        std = s[tr_rows].std(axis=0)
        decoder = build_decoder(
            kind="mlp_decoder",
            input_dim=s.shape[1],
            latent_dim=z.shape[1],
            hidden=cfg.hidden,
            depth=cfg.depth,
            input_mean=s[tr_rows].mean(axis=0),
            input_std=np.where(std < 1e-8, 1.0, std),
        )
    elif isinstance(decoder, MLPDecoder):
        std = s[tr_rows].std(axis=0)
        decoder.set_input_stats(s[tr_rows].mean(axis=0), np.where(std < 1e-8, 1.0, std))
    device = resolve_device(cfg.device)
    decoder.to(device).train()
    st, zt = torch.from_numpy(s).to(device), torch.from_numpy(z).to(device)
    opt = torch.optim.AdamW(decoder.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, cfg.steps), eta_min=cfg.lr * 0.05)
    hist: dict[str, list[float]] = {"step": [], "train_mse": [], "val_step": [], "val_mse": []}

    def val_mse():
        decoder.eval()
        with torch.no_grad():
            idx = torch.from_numpy(val_rows).to(device)
            out = float(F.mse_loss(decoder(st[idx]), zt[idx]))
        decoder.train()
        return out

    acc, n_acc = 0.0, 0
    t0 = time.perf_counter()
    for step in progress_bar(range(cfg.steps), cfg.progress, "decoder", cfg.steps):
        idx = torch.from_numpy(rng.choice(tr_rows, min(cfg.batch_size, len(tr_rows)), replace=False)).to(device)
        loss = F.mse_loss(decoder(st[idx]), zt[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        acc += float(loss.detach())
        n_acc += 1
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            hist["step"].append(step + 1)
            hist["train_mse"].append(acc / n_acc)
            acc, n_acc = 0.0, 0
            if n_val:
                hist["val_step"].append(step + 1)
                hist["val_mse"].append(val_mse())
    decoder.eval()
    with torch.no_grad():
        idx = torch.from_numpy(tr_rows).to(device)
        final = {
            "train_mse": float(F.mse_loss(decoder(st[idx]), zt[idx])),
            "target_var": float(zt[idx].var(dim=0).mean()),
            "seconds": time.perf_counter() - t0,
        }
    if n_val:
        final["val_mse"] = val_mse()
        decoder.eval()
    return TrainResult(decoder, hist, final, asdict(cfg))


__all__ = ["DecoderConfig", "train_decoder"]
