"""Measurement coupling ``z_t - h(s_t)`` for a recorded measurement s_t (proprioception) as a learned factor.

``h(s_t)`` is data, not a variable, so it is decoded once when the factor is
made; what remains in the graph is a latent tied to a constant target.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.validation import check_key, check_vector
from jlaw_gtsam.factors.base import LearnedFactor, LearnedRecord, check_finite
from jlaw_gtsam.factors.evaluation import check_network, decode_measurements, eye_stack, read_vectors
from jlaw_gtsam.factors.noise import check_noise_model


@dataclass(eq=False)
class LatentTargetRecord(LearnedRecord):
    """z - target with a constant target decoded by a network."""

    term: ClassVar[str] = "couple"
    identity_slots: ClassVar[tuple[int, ...]] = (0,)
    key_z: int = 0
    target: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def keys(self) -> tuple[int]:
        return (self.key_z,)

    @classmethod
    def evaluate(cls, records: Sequence[LatentTargetRecord], values: gtsam.Values, jacobians: bool):
        dim = records[0].dim
        z = read_vectors(values, [r.key_z for r in records], dim)
        res = z - np.stack([r.target for r in records])
        return res, ([eye_stack(len(records), dim)] if jacobians else None)


class ProprioCouplingFactor(LearnedFactor):
    """Measurement coupling for a recorded measurement s_t: ``z_t - h(s_t)``.

    Use `proprio_coupling_factors` to decode a whole sequence in one batch; ``target`` skips the decoder.
    """

    def __init__(self, decoder, key_z, measurement, noise_model, *, target=None):
        check_noise_model(noise_model, None, "ProprioCouplingFactor")
        dim = int(noise_model.dim())
        if target is None:
            s = check_vector(measurement, "measurement")
            target = decode_measurements(check_network(decoder, "decoder"), s[None], dim)[0]
        super().__init__(
            LatentTargetRecord(
                noise_model=noise_model,
                dim=dim,
                key_z=check_key(key_z, "key_z"),
                target=check_vector(target, "decoded target", dim),
            )
        )


def proprio_coupling_factors(decoder, keys, measurements, noise_model) -> list[ProprioCouplingFactor]:
    """One `ProprioCouplingFactor` per row of ``measurements`` (T, S), decoded in one batch."""
    S = np.asarray(measurements, dtype=np.float64)
    if S.ndim != 2 or S.shape[0] != len(keys):
        raise JlawError(f"measurements must have shape ({len(keys)}, S), got {S.shape}")
    if not np.all(np.isfinite(S)):
        rows = np.nonzero(~np.isfinite(S).all(axis=1))[0]
        raise JlawError(f"measurements contain NaN or Inf at rows {rows[:5].tolist()}")
    check_noise_model(noise_model, None, "ProprioCouplingFactor")
    targets = decode_measurements(check_network(decoder, "decoder"), S, int(noise_model.dim()))
    check_finite(targets, [LatentTargetRecord(noise_model, noise_model.dim(), k) for k in keys], "decoded target")
    return [ProprioCouplingFactor(decoder, k, None, noise_model, target=t) for k, t in zip(keys, targets)]


def latent_target_factor(key_z, target, noise_model) -> ProprioCouplingFactor:
    """z_t tied to a fixed latent ``target`` (e.g. the latent block of alternating: z_t against h(x_t))."""
    return ProprioCouplingFactor(None, key_z, None, noise_model, target=target)


__all__ = ["LatentTargetRecord", "ProprioCouplingFactor", "proprio_coupling_factors", "latent_target_factor"]
