"""Phi_pred: the action-conditioned transition ``z_{t+1} - P(z_t, a_t)`` as a learned factor."""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.validation import check_key, check_vector
from jlaw_gtsam.factors.base import LearnedFactor, LearnedRecord, describe_batch
from jlaw_gtsam.factors.batching import network_key
from jlaw_gtsam.factors.evaluation import (
    check_network,
    eye_stack,
    predict_latents,
    predict_latents_pullback,
    read_vectors,
)
from jlaw_gtsam.factors.noise import check_noise_model


@dataclass(eq=False)
class TransitionRecord(LearnedRecord):
    term: ClassVar[str] = "pred"
    identity_slots: ClassVar[tuple[int, ...]] = (1,)
    network: torch.nn.Module = None
    key_z: int = 0
    key_z_next: int = 0
    action: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def keys(self) -> tuple[int, int]:
        return (self.key_z, self.key_z_next)

    def group_key(self, network_key: Callable[[Any], Hashable] = network_key) -> tuple:
        return (type(self), network_key(self.network), self.dim, self.action.shape[0])

    @classmethod
    def evaluate(cls, records: Sequence[TransitionRecord], values: gtsam.Values, jacobians: bool):
        first, dim = records[0], records[0].dim
        z = read_vectors(values, [r.key_z for r in records], dim)
        zn = read_vectors(values, [r.key_z_next for r in records], dim)
        a = np.stack([r.action for r in records])
        # -dP/dz directly (the tangent directions negated): no negated copy of the Jacobian stack
        pred, mJ = predict_latents(first.network, z, a, jacobians, describe_batch(records, "predictor"), -1.0)
        return zn - pred, (None if mJ is None else [mJ, eye_stack(len(records), dim)])

    @classmethod
    def evaluate_pullback(cls, records: Sequence[TransitionRecord], values: gtsam.Values):
        first, dim = records[0], records[0].dim
        z = read_vectors(values, [r.key_z for r in records], dim)
        zn = read_vectors(values, [r.key_z_next for r in records], dim)
        a = np.stack([r.action for r in records])
        pred, pull = predict_latents_pullback(first.network, z, a, describe_batch(records, "predictor"))
        return zn - pred, lambda c: [-pull(c), np.asarray(c, float)]


class TransitionFactor(LearnedFactor):
    """Action-conditioned prediction: ``z_{t+1} - P(z_t, a_t)``.

    ``predictor(z, a)`` takes z of shape (B, D) and a of shape (B, A) and
    returns (B, D); D is the noise model's dimension.
    """

    def __init__(self, predictor, key_z, key_z_next, action, noise_model):
        check_noise_model(noise_model, None, "TransitionFactor")
        super().__init__(
            TransitionRecord(
                noise_model=noise_model,
                dim=int(noise_model.dim()),
                network=check_network(predictor, "predictor"),
                key_z=check_key(key_z, "key_z"),
                key_z_next=check_key(key_z_next, "key_z_next"),
                action=check_vector(action, "action"),
            )
        )


__all__ = ["TransitionRecord", "TransitionFactor"]
