"""Phi_couple: pose-to-latent coupling ``z_t - h(x_t)`` as a learned factor.

The pose Jacobian is taken in GTSAM's tangent convention (``X.retract(xi) =
X * Exp(xi)``, xi = [omega, v]), so it is exact for GTSAM's solvers. A
coupling record also knows how to split itself for block coordinate descent:
in the pose block it is a unary factor ``target - h(x_t)`` with the current
latent as target, in the latent block a prior on ``z_t`` at ``h(x_t)``.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_key, check_vector
from jlaw_gtsam.factors.base import LearnedFactor, LearnedRecord, describe_batch
from jlaw_gtsam.factors.batching import memo_network_key, network_key
from jlaw_gtsam.factors.evaluation import (
    check_network,
    decode_poses,
    decode_poses_pullback,
    eye_stack,
    read_pose_matrices,
    read_vectors,
)
from jlaw_gtsam.factors.noise import check_noise_model


@dataclass(eq=False)
class CouplingRecord(LearnedRecord):
    """z - h(x); ``key_z`` None means z is the constant ``target`` (the pose block of alternating)."""

    term: ClassVar[str] = "couple"
    network: torch.nn.Module = None
    key_pose: int = 0
    key_z: int | None = None
    target: np.ndarray | None = None

    @property
    def keys(self) -> tuple[int, ...]:
        return (self.key_pose,) if self.key_z is None else (self.key_pose, self.key_z)

    def slot_dims(self) -> tuple[int, ...]:
        return (6,) if self.key_z is None else (6, self.dim)

    @property
    def identity_slots(self) -> tuple[int, ...]:  # type: ignore[override]
        return () if self.key_z is None else (1,)

    def group_key(self, network_key: Callable[[Any], Hashable] = network_key) -> tuple:
        return (type(self), network_key(self.network), self.dim, self.key_z is None)

    @property
    def joins_blocks(self) -> bool:
        """Whether it ties a pose to a latent variable (the factor alternating splits)."""
        return self.key_z is not None

    @classmethod
    def evaluate(cls, records: Sequence[CouplingRecord], values: gtsam.Values, jacobians: bool):
        first, dim = records[0], records[0].dim
        T = read_pose_matrices(values, [r.key_pose for r in records])
        dec, J = decode_poses(first.network, T, dim, jacobians, describe_batch(records, "decoder"))
        if first.key_z is None:
            z = np.stack([r.target for r in records])
            jac = None if J is None else [-J]
        else:
            z = read_vectors(values, [r.key_z for r in records], dim)
            jac = None if J is None else [-J, eye_stack(len(records), dim)]
        return z - dec, jac

    @classmethod
    def evaluate_pullback(cls, records: Sequence[CouplingRecord], values: gtsam.Values):
        first, dim = records[0], records[0].dim
        T = read_pose_matrices(values, [r.key_pose for r in records])
        dec, pull = decode_poses_pullback(first.network, T, dim, describe_batch(records, "decoder"))
        if first.key_z is None:
            return np.stack([r.target for r in records]) - dec, lambda c: [-pull(c)]
        z = read_vectors(values, [r.key_z for r in records], dim)
        return z - dec, lambda c: [-pull(c), np.asarray(c, float)]

    @staticmethod
    def decode(records: Sequence[CouplingRecord], values: gtsam.Values) -> np.ndarray:
        """h(x_t) (B, D) of every record, one batched call per decoder."""
        out = np.empty((len(records), records[0].dim)) if records else np.zeros((0, 0))
        groups: dict[Hashable, list[int]] = {}
        key = memo_network_key()
        for i, r in enumerate(records):
            groups.setdefault(key(r.network), []).append(i)
        for idx in groups.values():
            recs = [records[i] for i in idx]
            T = read_pose_matrices(values, [r.key_pose for r in recs])
            out[idx], _ = decode_poses(recs[0].network, T, recs[0].dim, False)
        return out

    def pose_block_factor(self, values: gtsam.Values, noise_model) -> CouplingFactor:
        """The pose-block version: ``z_t - h(x_t)`` with z_t fixed at its current value."""
        return CouplingFactor(self.network, self.key_pose, None, noise_model, target=values.atVector(self.key_z))


class CouplingFactor(LearnedFactor):
    """Pose-to-latent coupling: ``z_t - h(x_t)``.

    ``decoder(T)`` takes (B, 4, 4) homogeneous pose matrices (in the decoder's
    parameter dtype; float64 recommended) and returns (B, D). Pass ``target``
    instead of ``key_z`` to couple the pose to a fixed latent.
    """

    def __init__(self, decoder, key_pose, key_z, noise_model, target=None):
        check_noise_model(noise_model, None, "CouplingFactor")
        dim = int(noise_model.dim())
        if (key_z is None) == (target is None):
            raise JlawError("CouplingFactor needs exactly one of key_z and target")
        super().__init__(
            CouplingRecord(
                noise_model=noise_model,
                dim=dim,
                network=check_network(decoder, "decoder"),
                key_pose=check_key(key_pose, "key_pose"),
                key_z=None if key_z is None else check_key(key_z, "key_z"),
                target=None if target is None else check_vector(target, "target", dim),
            )
        )


__all__ = ["CouplingRecord", "CouplingFactor"]
