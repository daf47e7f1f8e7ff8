"""The world model: an encoder E(o) and an action-conditioned predictor, with its frameskip.

``transition()`` is the P(z, a) module the factor graph calls ((B, D), (B, A) -> (B, D)).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.encoder import build_encoder, encode, lewm_encoder_config
from jlaw_gtsam.models.predictor import build_predictor, lewm_predictor_config, transition_network


class WorldModel(nn.Module):
    """``encoder`` E(o) (pixels -> (B, D)) and ``predictor`` (see ``predictor.py``); ``frameskip`` raw steps per step.

    ``transition()`` is the P(z, a) module for the factor graph ((B, D), (B, A) -> (B, D)).
    """

    def __init__(self, encoder: nn.Module, predictor: nn.Module, frameskip: int = 1):
        super().__init__()
        if getattr(encoder, "latent_dim", None) != getattr(predictor, "latent_dim", None):
            raise JlawError(
                f"encoder latent_dim {getattr(encoder, 'latent_dim', None)} does not match "
                f"predictor latent_dim {getattr(predictor, 'latent_dim', None)}"
            )
        if frameskip < 1:
            raise JlawError(f"frameskip must be >= 1, got {frameskip}")
        self.encoder, self.predictor, self.frameskip = encoder, predictor, int(frameskip)

    @property
    def latent_dim(self) -> int:
        return self.encoder.latent_dim

    @property
    def action_dim(self) -> int:
        """Predictor action inputs per step (frameskip x raw action dim)."""
        return self.predictor.action_dim

    @property
    def history(self) -> int:
        return int(getattr(self.predictor, "history", 1))

    def transition(self) -> nn.Module:
        return transition_network(self.predictor)

    def encode(self, pixels, batch_size: int = 256) -> np.ndarray:
        """Embeddings (N, D) float64 of images (eval mode, no gradients): the latent targets E(o_t)."""
        return encode(self.encoder, pixels, batch_size)

    def forward(self, pixels) -> torch.Tensor:
        return self.encoder(pixels)


def build_world_model(
    action_dim: int,
    encoder: Mapping[str, Any] | None = None,
    predictor: Mapping[str, Any] | None = None,
    frameskip: int = 1,
    seed: int | None = 0,
    lewm: bool = False,
) -> WorldModel:
    """A fresh world model for raw actions of ``action_dim`` (the predictor sees frameskip x action_dim).

    Defaults: CNN encoder (64 px, D = 64) and residual MLP predictor. ``lewm=True``
    gives the LeWM sizes (ViT-tiny + 6-block transformer, history 3).
    ``encoder`` / ``predictor`` are config dicts overriding the defaults
    (e.g. ``{"kind": "vit"}``); ``seed`` makes the initialisation reproducible.
    """
    if seed is not None:
        torch.manual_seed(int(seed))
    enc_cfg = dict(lewm_encoder_config() if lewm else {"kind": "cnn"})
    enc_cfg.update(encoder or {})
    enc = build_encoder(enc_cfg)
    pred_cfg = dict(lewm_predictor_config(action_dim * frameskip, enc.latent_dim) if lewm else {"kind": "mlp"})
    pred_cfg.update(predictor or {})
    pred_cfg.setdefault("latent_dim", enc.latent_dim)
    pred_cfg.setdefault("action_dim", int(action_dim) * int(frameskip))
    return WorldModel(enc, build_predictor(pred_cfg), frameskip)


__all__ = ["WorldModel", "build_world_model"]
