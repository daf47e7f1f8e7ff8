"""The base of every learned factor: a record the batch engine reads, and the CustomFactor GTSAM calls.

A learned factor is a ``gtsam.CustomFactor`` (so it drops into any
``NonlinearFactorGraph``, GTSAM optimizer or ``ISAM2``) with a small record
beside it: keys, network, constant inputs, noise model. Each record type
evaluates *a list* of its records in one batched torch call
(`LearnedRecord.evaluate`); records that share a `group_key` are linearized
together by `jlaw_gtsam.linear.BatchLinearizer`. A new learned factor is one
record class and one factor class in one module (see ``transition.py``).

Finding the record of a factor in a graph never calls anyone's callback:
`jlaw_gtsam.factors.graph.Graph` keeps the records of the factors added
through it, and for plain ``gtsam.NonlinearFactorGraph``s every learned factor
carries its own noise-model object, registered here by identity; GTSAM hands
the same Python object back from ``factor.noiseModel()``.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gtsam
import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.factors.batching import network_key
from jlaw_gtsam.factors.noise import check_noise_model, clone_noise_model

#: Jacobians of one group: a list with one (B, D, n_i) stack per key slot, or None
Jacobians = "list[np.ndarray] | None"


@dataclass(eq=False)
class LearnedRecord:
    """Keys, network, constant inputs and noise model of one learned factor.

    Subclasses define ``keys``, ``group_key`` and the batched ``evaluate``; ``term`` names the
    MAP term the factor belongs to (for per-term reports).
    """

    term: ClassVar[str] = "learned"
    #: key slots whose Jacobian is the identity (+z): a hint for the linear solver's cost model
    identity_slots: ClassVar[tuple[int, ...]] = ()
    noise_model: gtsam.noiseModel.Base
    dim: int

    @property
    def keys(self) -> tuple[int, ...]:  # pragma: no cover - abstract
        raise NotImplementedError

    def slot_dims(self) -> tuple[int, ...]:
        """Tangent dimension of each key slot (vectors: ``dim``); poses override with 6."""
        return (self.dim,) * len(self.keys)

    def group_key(self, network_key: Callable[[Any], Hashable] = network_key) -> Hashable:
        """Records with equal group keys are evaluated in one batched call (same type, same network).

        Subclasses with a network include ``network_key(self.network)``: equal for the same object and for
        wrappers of the same parameters (`jlaw_gtsam.factors.batching`).
        """
        return (type(self), self.dim)

    @classmethod
    def evaluate(
        cls, records: Sequence[LearnedRecord], values: gtsam.Values, jacobians: bool
    ) -> tuple[np.ndarray, list[np.ndarray] | None]:  # pragma: no cover - abstract
        """Unwhitened residuals (B, D) and, when asked, one Jacobian stack (B, D, n_i) per key slot."""
        raise NotImplementedError

    @classmethod
    def evaluate_pullback(
        cls, records: Sequence[LearnedRecord], values: gtsam.Values
    ) -> tuple[np.ndarray, Callable[[np.ndarray], list[np.ndarray]]]:
        """Residuals (B, D) and their pullback: a cotangent (B, D) -> one ``J_i^T c`` (B, n_i) per key slot.

        What a gradient (first-order) solver needs. This default forms the Jacobians; records with a
        network override it with one reverse-mode pass."""
        res, jac = cls.evaluate(records, values, True)
        return res, lambda c: [np.einsum("bdn,bd->bn", J, c) for J in jac]

    def describe(self) -> str:
        return f"{type(self).__name__}({', '.join(key_name(k) for k in self.keys)})"


def evaluate_records(
    records: Sequence[LearnedRecord], values: gtsam.Values, jacobians: bool
) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """Residuals and Jacobians of one group (records of one type and network), finiteness checked."""
    res, jac = type(records[0]).evaluate(records, values, jacobians)
    check_finite(res, records, "residual")
    if jac is not None:
        for J in jac:
            check_finite(J, records, "Jacobian")
    return res, jac


def evaluate_records_pullback(
    records: Sequence[LearnedRecord], values: gtsam.Values
) -> tuple[np.ndarray, Callable[[np.ndarray], list[np.ndarray]]]:
    """Residuals and pullback of one group, finiteness checked (residuals now, gradients when pulled)."""
    res, pull = type(records[0]).evaluate_pullback(records, values)
    check_finite(res, records, "residual")

    def checked(c: np.ndarray) -> list[np.ndarray]:
        grads = pull(c)
        for g in grads:
            check_finite(g, records, "gradient")
        return grads

    return res, checked


def describe_batch(records: Sequence[LearnedRecord], role: str) -> str:
    if len(records) == 1:
        return f"{role} of {records[0].describe()}"
    return f"{role} (batch of {len(records)} factors)"


def check_finite(arr: np.ndarray, records: Sequence[LearnedRecord], what: str) -> None:
    if arr.ndim and arr.shape[0] and arr.strides[0] == 0:
        arr = arr[:1]  # a broadcast stack (an identity block): one copy to check
    with np.errstate(all="ignore"):
        if np.isfinite(np.sum(arr)):  # one pass, no temporary; an overflow to inf is re-checked exactly
            return
    if not np.all(np.isfinite(arr)):
        bad = np.unique(np.nonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)))[0])
        names = ", ".join(records[i].describe() for i in bad[:5])
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise JlawError(f"non-finite {what} (NaN or Inf) in {names}{more}; check the network and its inputs")


# ---------------------------------------------------------------------------
# From a factor in a graph back to its record, without calling any callback

_BY_NOISE: dict[int, weakref.ref] = {}


def _register(record: LearnedRecord) -> None:
    key = id(record.noise_model)

    def forget(_ref, key=key):
        if _BY_NOISE.get(key) is _ref:
            del _BY_NOISE[key]

    _BY_NOISE[key] = weakref.ref(record, forget)


def record_of(factor) -> LearnedRecord | None:
    """The record behind a learned factor of this package, or None for any other factor (nothing is called)."""
    if isinstance(factor, LearnedFactor):
        return factor.record
    if not isinstance(factor, gtsam.CustomFactor):
        return None
    noise = factor.noiseModel()
    ref = _BY_NOISE.get(id(noise))
    record = ref() if ref is not None else None
    if record is None or record.noise_model is not noise:
        return None
    return record


def _make_callback(record: LearnedRecord):
    """The per-factor callback GTSAM's own optimizers call (the slow path; our solvers batch instead)."""
    slot_dims = record.slot_dims()

    def callback(this, values, H):
        res, jac = evaluate_records([record], values, H is not None)
        if H is not None:
            for i, J in enumerate(jac):
                Ji = np.ascontiguousarray(J[0], dtype=np.float64)
                if Ji.shape != (record.dim, slot_dims[i]):  # never hand GTSAM a wrong shape
                    raise JlawError(
                        f"{record.describe()}: Jacobian {i} has shape {Ji.shape}, "
                        f"expected ({record.dim}, {slot_dims[i]})"
                    )
                H[i] = Ji
        return np.ascontiguousarray(res[0], dtype=np.float64)

    return callback


class LearnedFactor(gtsam.CustomFactor):
    """A ``gtsam.CustomFactor`` evaluating its record; ``factor.record`` is that record."""

    def __init__(self, record: LearnedRecord):
        check_noise_model(record.noise_model, record.dim, record.describe())
        # a noise-model object of its own, so that record_of finds the record from the factor alone
        record.noise_model = clone_noise_model(record.noise_model)
        super().__init__(record.noise_model, list(record.keys), _make_callback(record))
        self.record = record
        _register(record)

    def __repr__(self) -> str:
        return self.record.describe()


__all__ = [
    "LearnedRecord",
    "LearnedFactor",
    "record_of",
    "evaluate_records",
    "evaluate_records_pullback",
    "check_finite",
    "describe_batch",
]
