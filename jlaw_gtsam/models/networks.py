"""Small networks with the call signatures the learned factors expect.

- predictor ``P(z, a)``: (B, D), (B, A) -> (B, D)
- pose decoder ``h(T)``: (B, 4, 4) -> (B, D)
- measurement decoder ``h(s)``: (B, S) -> (B, D)

Each has a ``kind`` and a ``config()`` from which `jlaw_gtsam.models.predictor.build_predictor` /
``build_decoder`` rebuild it, so checkpoints can hold them.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


def mlp(sizes: list[int], activation=nn.Tanh) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def pose_features(T: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) -> (B, 12): translation and the rotation matrix entries (smooth on SE(3))."""
    return torch.cat([T[:, :3, 3], T[:, :3, :3].reshape(T.shape[0], 9)], dim=-1)


class ResidualMLPPredictor(nn.Module):
    """P(z, a) = z + MLP([z, a]): the identity plus a learned change, a good default for slow latents."""

    kind = "residual_mlp"

    def __init__(self, latent_dim: int, action_dim: int, hidden: int = 64, depth: int = 2):
        super().__init__()
        self.latent_dim, self.action_dim = latent_dim, action_dim
        self._cfg = dict(latent_dim=int(latent_dim), action_dim=int(action_dim), hidden=int(hidden), depth=int(depth))
        self.net = mlp([latent_dim + action_dim] + [hidden] * depth + [latent_dim])

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg}

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z + self.net(torch.cat([z, a], dim=-1))


class PoseDecoder(nn.Module):
    """h(x): an MLP of the pose's translation and rotation entries."""

    kind = "pose_decoder"

    def __init__(self, latent_dim: int, hidden: int = 64, depth: int = 2):
        super().__init__()
        self.latent_dim = latent_dim
        self._cfg = dict(latent_dim=int(latent_dim), hidden=int(hidden), depth=int(depth))
        self.net = mlp([12] + [hidden] * depth + [latent_dim])

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg}

    def forward(self, T: torch.Tensor) -> torch.Tensor:
        return self.net(pose_features(T))


class MeasurementDecoder(nn.Module):
    """h(s) for a recorded measurement vector s (e.g. proprioception)."""

    kind = "measurement_decoder"

    def __init__(self, measurement_dim: int, latent_dim: int, hidden: int = 64, depth: int = 2):
        super().__init__()
        self.latent_dim = latent_dim
        self._cfg = dict(
            measurement_dim=int(measurement_dim), latent_dim=int(latent_dim), hidden=int(hidden), depth=int(depth)
        )
        self.net = mlp([measurement_dim] + [hidden] * depth + [latent_dim])

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg}

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s)


class PoseFeatureDecoder(nn.Module):
    """h(x) on (B, 4, 4) poses: a measurement decoder (e.g. an ``MLPDecoder``, with input z-scoring) of the
    12 pose features. Checkpoints hold the inner decoder; wrap it again after loading."""

    def __init__(self, mlp: nn.Module):
        super().__init__()
        self.mlp = mlp
        self.latent_dim = getattr(mlp, "latent_dim", None)

    def forward(self, T: torch.Tensor) -> torch.Tensor:
        return self.mlp(pose_features(T))
