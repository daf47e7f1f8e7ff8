"""Linearize a graph with one batched torch call per network.

GTSAM's own optimizers call a Python factor once per linearization with a
copy of the whole Values, which makes graphs of Python factors quadratic in
size. Here the learned factors of a graph are grouped by network, evaluated
together, whitened with numpy and handed to GTSAM as ready ``JacobianFactor``s;
the native factors are linearized by GTSAM itself. The result is the same
Gaussian factor graph that ``graph.linearize(values)`` would give.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.factors.base import LearnedRecord, evaluate_records
from jlaw_gtsam.factors.batching import group_records
from jlaw_gtsam.factors.graph import records_and_terms
from jlaw_gtsam.factors.noise import base_gaussian


class NoiseBatch:
    """Whitening and robust reweighting of a stack of residuals, as GTSAM's NoiseModelFactor does it."""

    def __init__(self, models: list):
        bases = [base_gaussian(m) for m in models]
        self.robust = [m.robust() if isinstance(m, gtsam.noiseModel.Robust) else None for m in models]
        self.any_robust = any(r is not None for r in self.robust)
        if all(isinstance(b, gtsam.noiseModel.Diagonal) for b in bases):
            self.inv_sigma = np.stack([1.0 / np.asarray(b.sigmas()) for b in bases])  # (B, D)
            self.R = None
        else:
            self.inv_sigma = None
            self.R = np.stack([np.asarray(b.R()) for b in bases])  # (B, D, D)

    def __getitem__(self, sl: slice) -> NoiseBatch:
        """The models of rows ``sl`` (a slice), sharing this batch's arrays."""
        out = object.__new__(NoiseBatch)
        out.robust = self.robust[sl]
        out.any_robust = any(r is not None for r in out.robust)
        out.inv_sigma = None if self.inv_sigma is None else self.inv_sigma[sl]
        out.R = None if self.R is None else self.R[sl]
        return out

    def whiten(self, r: np.ndarray) -> np.ndarray:
        if self.R is None:
            return r * self.inv_sigma
        return np.einsum("bij,bj->bi", self.R, r)

    def whiten_jacobian(self, J: np.ndarray) -> np.ndarray:
        if self.R is None:
            # the same products as J * inv_sigma[:, :, None], written C-contiguous in one pass: torch
            # Jacobians arrive as strided views, and numpy's broadcasting over those is several times slower
            out = torch.empty(J.shape, dtype=torch.float64)
            torch.mul(as_tensor(J), torch.from_numpy(self.inv_sigma)[:, :, None], out=out)
            return out.numpy()
        return np.einsum("bij,bjk->bik", self.R, J)

    def sqrt_weights(self, wr: np.ndarray) -> np.ndarray | None:
        if not self.any_robust:
            return None
        norms = np.linalg.norm(wr, axis=1)
        return np.sqrt([1.0 if est is None else est.weight(float(n)) for est, n in zip(self.robust, norms)])

    def losses(self, wr: np.ndarray) -> np.ndarray:
        sq = np.einsum("bi,bi->b", wr, wr)
        if not self.any_robust:
            return 0.5 * sq
        return np.array([0.5 * s if est is None else est.loss(float(np.sqrt(s))) for est, s in zip(self.robust, sq)])


def chunk_size(dim: int) -> int:
    """Records per batched Jacobian call: forward-mode tangents of ~dim x chunk x width stay in cache.

    Measured here (MLP 66-128-64, 2,047 factors) with ``vmap(jvp)``: chunks of 128 took 0.36 s against
    0.95 s for one batch of 2,047 at D=64, and 3.5 s against 10.3 s at D=192. With the traced tangent pass
    (`jlaw_gtsam.factors.jacobians`) at D=64: 85 ms in chunks of 256, 105 ms in chunks of 128, 102 ms in one.
    """
    return int(min(1024, max(64, 2**20 // max(dim * dim, 1))))


def chunk_count(group: _Group) -> int:
    """How many batched calls `jacobian_chunks` makes for a group."""
    c = chunk_size(group.records[0].dim)
    return -(-len(group.records) // c)


def jacobian_chunks(group: _Group, values) -> Iterator[tuple]:
    """(records, noise, residuals, Jacobians) for consecutive chunks of a group's records."""
    c = chunk_size(group.records[0].dim)
    for lo in range(0, len(group.records), c):
        sl = slice(lo, lo + c)
        records = group.records[sl]
        res, jac = evaluate_records(records, values, True)
        yield records, group.noise[sl], res, jac


def check_shapes(records: Sequence[LearnedRecord], res: np.ndarray, jac: list[np.ndarray]) -> None:
    """Residuals (B, D) and one Jacobian stack (B, D, n_i) per key slot, as GTSAM must get them (it checks nothing)."""
    first = records[0]
    dims = first.slot_dims()
    if res.shape != (len(records), first.dim) or len(jac) != len(dims):
        raise JlawError(
            f"{first.describe()}: residuals of shape {res.shape} and {len(jac)} Jacobians, expected "
            f"({len(records)}, {first.dim}) and {len(dims)}"
        )
    for i, (J, n) in enumerate(zip(jac, dims)):
        if J.shape != (len(records), first.dim, n):
            raise JlawError(f"{first.describe()}: Jacobian {i} has shape {J.shape[1:]}, expected ({first.dim}, {n})")


def jacobian_factors(
    records: Sequence[LearnedRecord], noise: NoiseBatch, res: np.ndarray, jac: list[np.ndarray], unit
) -> list[gtsam.JacobianFactor]:
    """Whitened, robustly reweighted ``JacobianFactor``s of one evaluated chunk of records (in their order)."""
    check_shapes(records, res, jac)
    wr = noise.whiten(res)
    wj = [noise.whiten_jacobian(J) for J in jac]
    sw = noise.sqrt_weights(wr)
    if sw is not None:
        wr = wr * sw[:, None]
        wj = [J * sw[:, None, None] for J in wj]
    b = -wr
    out = []
    for i, rec in enumerate(records):
        keys = rec.keys
        if len(keys) == 1:
            out.append(gtsam.JacobianFactor(keys[0], wj[0][i], b[i], unit))
        elif len(keys) == 2:
            out.append(gtsam.JacobianFactor(keys[0], wj[0][i], keys[1], wj[1][i], b[i], unit))
        elif len(keys) == 3:
            out.append(gtsam.JacobianFactor(keys[0], wj[0][i], keys[1], wj[1][i], keys[2], wj[2][i], b[i], unit))
        else:  # GTSAM's Python constructors stop at three keys
            raise JlawError(f"{rec.describe()}: learned factors with more than three keys are not supported")
    return out


def linearize_records(records: Sequence[LearnedRecord], values: gtsam.Values) -> list[gtsam.JacobianFactor]:
    """The whitened ``JacobianFactor`` of every record at ``values``, one batched evaluation per network group
    (chunked), in the order of ``records``."""
    out: list = [None] * len(records)
    pos = {id(r): i for i, r in enumerate(records)}
    for recs in group_records(records).values():
        group = _Group(
            list(recs), "", NoiseBatch([r.noise_model for r in recs]), gtsam.noiseModel.Unit.Create(recs[0].dim)
        )
        for chunk, noise, res, jac in jacobian_chunks(group, values):
            for rec, f in zip(chunk, jacobian_factors(chunk, noise, res, jac, group.unit)):
                out[pos[id(rec)]] = f
    return out


@dataclass
class _Group:
    records: list[LearnedRecord]
    term: str
    noise: NoiseBatch
    unit: gtsam.noiseModel.Base


class BatchLinearizer:
    """The learned factors of ``graph`` grouped by network, plus a graph of its native factors."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph, terms: list[str] | None = None):
        if not isinstance(graph, gtsam.NonlinearFactorGraph):
            raise JlawError(f"expected a gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
        self.native = gtsam.NonlinearFactorGraph()
        self.native_terms: list[str] = []
        learned: list[LearnedRecord] = []
        term_of: dict[int, str] = {}
        self.keys: set[int] = set()
        for _, factor, record, term in records_and_terms(graph, terms):
            self.keys.update(factor.keys())
            if record is None:
                self.native.add(factor)
                self.native_terms.append(term)
            else:
                learned.append(record)
                term_of[id(record)] = term
        grouped = group_records(learned, lambda r: term_of[id(r)])
        self.groups = [
            _Group(recs, term, NoiseBatch([r.noise_model for r in recs]), gtsam.noiseModel.Unit.Create(recs[0].dim))
            for (_, term), recs in grouped.items()
        ]
        self._native_by_term: dict[str, gtsam.NonlinearFactorGraph] | None = None

    @property
    def num_learned(self) -> int:
        return sum(len(g.records) for g in self.groups)

    def check_values(self, values: gtsam.Values) -> None:
        missing = [k for k in self.keys if not values.exists(k)]
        if missing:
            names = ", ".join(key_name(k) for k in sorted(missing)[:8])
            more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
            raise JlawError(f"the graph uses variables with no initial value: {names}{more}")

    def _whitened(self, group: _Group, values, jacobians: bool):
        res, jac = evaluate_records(group.records, values, jacobians)
        wr = group.noise.whiten(res)
        wj = None if jac is None else [group.noise.whiten_jacobian(J) for J in jac]
        return wr, wj

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        gfg = self.native.linearize(values)
        for group in self.groups:
            for records, noise, res, jac in jacobian_chunks(group, values):
                for f in jacobian_factors(records, noise, res, jac, group.unit):
                    gfg.add(f)
        return gfg

    def learned_losses(self, values: gtsam.Values) -> list[tuple[str, np.ndarray]]:
        out = []
        for group in self.groups:
            wr, _ = self._whitened(group, values, False)
            out.append((group.term, group.noise.losses(wr)))
        return out

    def error(self, values: gtsam.Values) -> float:
        """The objective, equal to ``graph.error(values)``."""
        return float(self.native.error(values) + sum(l.sum() for _, l in self.learned_losses(values)))

    def term_errors(self, values: gtsam.Values) -> dict[str, float]:
        out: dict[str, float] = defaultdict(float)
        if self._native_by_term is None:  # one graph per term: one GTSAM call each, not one per factor
            self._native_by_term = defaultdict(gtsam.NonlinearFactorGraph)
            for i in range(self.native.size()):
                self._native_by_term[self.native_terms[i]].add(self.native.at(i))
        for term, graph in self._native_by_term.items():
            out[term] += graph.error(values)
        for term, losses in self.learned_losses(values):
            out[term] += float(losses.sum())
        return dict(out)


def as_tensor(a: np.ndarray) -> torch.Tensor:
    """A torch view of a float64 array (a copy only for broadcast, negatively strided or read-only arrays)."""
    if (a.strides and min(a.strides) <= 0) or not a.flags.writeable:
        a = np.array(a)
    return torch.from_numpy(a)
