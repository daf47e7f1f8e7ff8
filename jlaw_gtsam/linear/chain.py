"""Normal equations of chain-structured graphs (with an optional border) and their block-tridiagonal solve.

A J-LAW chain (latents z_t, poses x_t, factors within a time step or between
two consecutive ones) has a block-tridiagonal Hessian when the variables of
one step form one block. A few variables that tie far-apart steps together
(landmarks seen at several times, loop closures) are moved to a *border*: the
Hessian is then ``[[C, E], [E^T, F]]`` with C block-tridiagonal, and the
border is eliminated last through its Schur complement ``F - E^T C^-1 E``.

Stages come from the graph (`ChainLayout.find`): either the ranks of the keys'
``Symbol`` indices, with a border chosen greedily to cover every factor that
spans more than two consecutive stages, or the breadth-first level structure
of the variable graph (every factor then joins one level or two adjacent
ones, whatever the keys are). GTSAM's general multifrontal solver handles
these structures correctly but slowly for dense blocks (it converts every
JacobianFactor to a Hessian with Eigen kernels and cannot see that half of the
blocks are scaled identities). Here the whitened rows are kept as dense or
diagonal blocks, the normal equations summed per stage with batched BLAS
calls (native vector priors and between factors included, from arrays), and
the system solved by a block Cholesky recursion in torch (float64).
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from dataclasses import dataclass

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.factors.evaluation import read_vectors
from jlaw_gtsam.linear.linearizer import BatchLinearizer, NoiseBatch, as_tensor, jacobian_chunks

#: at most this many border dimensions (its Schur complement is dense)
MAX_BORDER_DIMS = 512


class OverDeadline(Exception):
    """A chain assembly or solve given a deadline ran past it (``linear_solver="auto"``'s trial gives up)."""


def _check_deadline(deadline: float | None) -> None:
    if deadline is not None and time.perf_counter() > deadline:
        raise OverDeadline


@dataclass
class WhitenedRows:
    """Whitened, robustly reweighted rows of B factors sharing one key layout: ``||A delta - b||^2``.

    ``blocks[i]`` is the block of key slot i: (B, m, n_i) dense, or (B, n_i)
    holding the diagonal of a square block when ``diag[i]``.
    """

    keys: np.ndarray  # (B, k) int64 keys
    blocks: list[np.ndarray]
    diag: list[bool]
    b: np.ndarray  # (B, m)
    scale: float = 1.0  # the dense blocks are still to be multiplied by this (one whitening scalar for all rows)


def _is_identity_stack(J: np.ndarray) -> bool:
    """A broadcast identity, as `evaluate_records` returns for the z_{t+1} slot of a transition."""
    return (
        J.ndim == 3
        and J.shape[1] == J.shape[2]
        and J.shape[0] > 0
        and J.strides[0] == 0
        and np.array_equal(J[0], np.eye(J.shape[1]))
    )


def _learned_rows(records, noise: NoiseBatch, res: np.ndarray, jac: list[np.ndarray]) -> WhitenedRows:
    wr = noise.whiten(res)
    sw = noise.sqrt_weights(wr)
    # one isotropic sigma for every row and no robust weights (a Gaussian transition, say): the dense blocks
    # stay as the network gave them and the scalar goes into the products (no whitened copy of the Jacobians)
    scalar = sw is None and noise.R is None and bool(np.all(noise.inv_sigma == noise.inv_sigma.flat[0]))
    blocks, diag = [], []
    for J in jac:
        if noise.R is None and _is_identity_stack(J):
            d = noise.inv_sigma if sw is None else noise.inv_sigma * sw[:, None]
            blocks.append(np.ascontiguousarray(d, dtype=np.float64))
            diag.append(True)
        elif scalar:
            blocks.append(J)
            diag.append(False)
        else:
            A = noise.whiten_jacobian(J)
            blocks.append(A if sw is None else A * sw[:, None, None])
            diag.append(False)
    b = -wr if sw is None else -(wr * sw[:, None])
    keys = np.array([rec.keys for rec in records], dtype=np.int64)
    return WhitenedRows(keys, blocks, diag, b, float(noise.inv_sigma.flat[0]) if scalar else 1.0)


# ---------------------------------------------------------------------------
# Native vector priors and between factors, from arrays (no GTSAM linearization, no per-factor objects)


def _diagonal_model(model) -> bool:
    base = model.noise() if isinstance(model, gtsam.noiseModel.Robust) else model
    return isinstance(base, gtsam.noiseModel.Diagonal)


class NativeVectorGroup:
    """``PriorFactorVector``s (``x - mu``) or ``BetweenFactorVector``s (``x_j - x_i - mu``) of one dimension with
    diagonal (optionally robust) noise: residuals, whitening and robust weights in numpy, as GTSAM computes them."""

    def __init__(self, kind: str, factors: list, noise: NoiseBatch | None = None):
        self.kind = kind
        self.keys = np.array([list(f.keys()) for f in factors], dtype=np.int64)
        self._cols = [self.keys[:, i].tolist() for i in range(self.keys.shape[1])]
        measured = [f.prior() if kind == "prior" else f.measured() for f in factors]
        self.mu = np.stack([np.asarray(m, dtype=np.float64) for m in measured])
        self.noise = noise if noise is not None else NoiseBatch([f.noiseModel() for f in factors])
        self.dim = self.mu.shape[1]

    @staticmethod
    def split(graph: gtsam.NonlinearFactorGraph) -> tuple[list[NativeVectorGroup], gtsam.NonlinearFactorGraph]:
        """The batchable vector factors of ``graph`` as groups, and a graph of the others."""
        buckets: dict[tuple, list] = defaultdict(list)
        rest = gtsam.NonlinearFactorGraph()
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None:
                continue
            if isinstance(f, gtsam.PriorFactorVector) and _diagonal_model(f.noiseModel()):
                buckets[("prior", f.dim())].append(f)
            elif isinstance(f, gtsam.BetweenFactorVector) and _diagonal_model(f.noiseModel()):
                buckets[("between", f.dim())].append(f)
            else:
                rest.add(f)
        groups = []
        for (kind, _), fs in buckets.items():
            with np.errstate(divide="ignore"):
                noise = NoiseBatch([f.noiseModel() for f in fs])
            ok = np.all(np.isfinite(noise.inv_sigma), axis=1)  # constrained (sigma 0) rows stay with GTSAM
            if not np.all(ok):
                for f in (f for f, good in zip(fs, ok) if not good):
                    rest.add(f)
                fs = [f for f, good in zip(fs, ok) if good]
                if not fs:
                    continue
                noise = NoiseBatch([f.noiseModel() for f in fs])
            groups.append(NativeVectorGroup(kind, fs, noise))
        return groups, rest

    def rows(self, values: gtsam.Values) -> WhitenedRows:
        if self.kind == "prior":
            r = read_vectors(values, self._cols[0], self.dim) - self.mu
        else:
            r = read_vectors(values, self._cols[1], self.dim) - read_vectors(values, self._cols[0], self.dim)
            r -= self.mu
        wr = self.noise.whiten(r)
        sw = self.noise.sqrt_weights(wr)
        d = self.noise.inv_sigma if sw is None else self.noise.inv_sigma * sw[:, None]
        b = -wr if sw is None else -(wr * sw[:, None])
        blocks = [d] if self.kind == "prior" else [-d, d]
        return WhitenedRows(self.keys, blocks, [True] * len(blocks), b)


# ---------------------------------------------------------------------------
# Where every variable sits


def _stage_index(key: int) -> int:
    return int(gtsam.Symbol(key).index())


@dataclass
class ChainLayout:
    """Stage and offset of every variable (stage -1: the border, offset into the border block)."""

    keys: np.ndarray  # sorted int64
    stage: np.ndarray  # per key; -1 for the border
    offset: np.ndarray  # per key: within its stage block, or within the border
    dims: np.ndarray
    num_stages: int
    n: int  # the (padded) stage block size
    m: int  # border dimensions
    used: np.ndarray  # dims used per stage (the rest is padding)
    how: str  # "index" or "levels"

    @property
    def cost_terms(self) -> dict:
        """What the solve cost depends on (for `jlaw_gtsam.linear.cost`)."""
        return {"stages": self.num_stages, "n": self.n, "m": self.m}

    @classmethod
    def _from_stages(cls, keys, dims: dict, stage_of: dict, how: str) -> ChainLayout:
        ks = np.array(sorted(keys), dtype=np.int64)
        chain = sorted({s for s in stage_of.values() if s >= 0})
        rank = {s: r for r, s in enumerate(chain)}
        S = len(chain)
        used = np.zeros(S, dtype=np.int64)
        stage = np.empty(ks.size, dtype=np.int64)
        offset = np.empty(ks.size, dtype=np.int64)
        m = 0
        for i, k in enumerate(ks):
            s = stage_of[int(k)]
            if s < 0:
                stage[i], offset[i] = -1, m
                m += dims[int(k)]
            else:
                r = rank[s]
                stage[i], offset[i] = r, used[r]
                used[r] += dims[int(k)]
        n = int(used.max()) if S else 0
        return cls(ks, stage, offset, np.array([dims[int(k)] for k in ks]), S, n, m, used, how)

    @classmethod
    def find(cls, keys, dims: dict, factor_keys: list[tuple]) -> tuple[list[ChainLayout], str]:
        """Candidate layouts (possibly none, with the reason): by key index with a border, and by levels."""
        keys = sorted(keys)
        if not keys:
            return [], "the graph has no variables"
        out, why = [], []
        lay, reason = _index_layout(keys, dims, factor_keys)
        if lay is not None:
            out.append(cls._from_stages(keys, dims, lay, "index"))
            if out[0].m == 0 and np.all(out[0].used == out[0].n):
                return out, ""  # a clean chain by key index: levels cannot do better
        else:
            why.append(reason)
        lev, reason = _level_layout(keys, factor_keys)
        if lev is not None:
            cand = cls._from_stages(keys, dims, lev, "levels")
            if not out or cand.n < out[0].n or cand.m < out[0].m:
                out.append(cand)
        else:
            why.append(reason)
        return out, "; ".join(why)


def _index_layout(keys, dims, factor_keys) -> tuple[dict | None, str]:
    """Stages by Symbol index; a greedy border covers every factor spanning non-adjacent stages."""
    index = {k: _stage_index(k) for k in keys}
    border: set[int] = set()
    border_dims = 0
    while True:
        ranks = {v: r for r, v in enumerate(sorted({index[k] for k in keys if k not in border}))}
        far: list[tuple] = []
        for fk in factor_keys:
            st = [ranks[index[k]] for k in fk if k not in border]
            if st and max(st) - min(st) > 1:
                far.append(fk)
        if not far:
            return {k: (-1 if k in border else ranks[index[k]]) for k in keys}, ""
        # greedy cover of the far-reaching factors: the variable in most of them (then the smallest, the latest)
        count: dict[int, int] = defaultdict(int)
        for fk in far:
            for k in fk:
                if k not in border:
                    count[k] += 1
        uncovered = list(far)
        while uncovered:
            pick = max(count, key=lambda k: (count[k], -dims[k], k))
            border.add(pick)
            border_dims += dims[pick]
            if border_dims > MAX_BORDER_DIMS:
                names = ", ".join(key_name(k) for k in uncovered[0])
                return None, (
                    f"a factor joins non-adjacent steps ({names}) and a border of at most {MAX_BORDER_DIMS} "
                    "dimensions does not cover all such factors"
                )
            still = []
            for fk in uncovered:
                if pick in fk:
                    for k in fk:
                        if k in count:
                            count[k] -= 1
                else:
                    still.append(fk)
            uncovered = still
            count = {k: c for k, c in count.items() if c > 0 and k not in border}
        # the ranks may have changed (an index value left the chain): check again


def _level_layout(keys, factor_keys) -> tuple[dict | None, str]:
    """Breadth-first levels from a pseudo-peripheral variable: every factor joins one level or two adjacent ones."""
    adj: dict[int, set[int]] = {k: set() for k in keys}
    for fk in factor_keys:
        for a in fk:
            adj[a].update(b for b in fk if b != a)

    def bfs(start):
        level = {start: 0}
        q = deque([start])
        while q:
            v = q.popleft()
            for u in adj[v]:
                if u not in level:
                    level[u] = level[v] + 1
                    q.append(u)
        return level

    stage: dict[int, int] = {}
    base = 0
    for k in keys:  # each connected component gets its own run of levels
        if k in stage:
            continue
        level = bfs(k)
        far = max(level, key=lambda v: (level[v], v))
        level = bfs(far)
        far2 = max(level, key=lambda v: (level[v], v))
        level = bfs(far2)
        for v, lv in level.items():
            stage[v] = base + lv
        base += max(level.values()) + 2  # a gap: components never share a stage pair
    return stage, ""


# ---------------------------------------------------------------------------
# Normal equations


@dataclass
class NormalEquations:
    """``H = A^T A`` of the chain part as diagonal blocks (S, n, n) and super-diagonal blocks (S-1, n, n),
    ``g = A^T b``; with a border also ``E`` (S, n, m), ``F`` (m, m) and ``gb`` (m,)."""

    Hd: np.ndarray
    Ho: np.ndarray
    g: np.ndarray
    half_bb: float  # 0.5 ||b||^2, the linear error at delta = 0
    E: np.ndarray | None = None
    F: np.ndarray | None = None
    gb: np.ndarray | None = None

    def model_decrease(self, x) -> float:
        """0.5||b||^2 - 0.5||A x - b||^2 = g.x - 0.5 x^T H x (computed from H: a check, not used by LM)."""
        xc, xb = x
        xt = torch.from_numpy(np.ascontiguousarray(xc))[:, :, None]
        quad = float(torch.vdot(xt.flatten(), torch.bmm(torch.from_numpy(self.Hd), xt).flatten()))
        if len(self.Ho):  # x^T H x = sum_s x_s^T Hd_s x_s + 2 sum_s x_s^T Ho_s x_{s+1}
            quad += 2.0 * float(torch.vdot(xt[:-1].flatten(), torch.bmm(torch.from_numpy(self.Ho), xt[1:]).flatten()))
        lin = float(np.vdot(self.g, xc))
        if xb is not None and xb.size:
            quad += 2.0 * float(np.einsum("sn,snm,m->", xc, self.E, xb)) + float(xb @ self.F @ xb)
            lin += float(np.vdot(self.gb, xb))
        return lin - 0.5 * quad

    def decrease_from_solution(self, x, lam: float) -> float:
        """The same decrease for the solution of ``(H + lam I) x = g``: ``x^T H x = g.x - lam |x|^2``, so it is
        ``0.5 g.x + 0.5 lam |x|^2`` (equal to rounding, and O(size) instead of another pass over H)."""
        xc, xb = x
        g, xt = torch.from_numpy(self.g).flatten(), torch.from_numpy(np.ascontiguousarray(xc)).flatten()
        gx, xx = float(torch.dot(g, xt)), float(torch.dot(xt, xt))
        if xb is not None and xb.size:
            gx += float(np.dot(self.gb, xb))
            xx += float(np.dot(xb, xb))
        return 0.5 * gx + 0.5 * lam * xx


def _native_sparse(gfg: gtsam.GaussianFactorGraph, layout: ChainLayout, max_pairs_per_entry: int = 32):
    """Normal-equation contributions of linearized native factors from their nonzeros: a dict of arrays, or None
    when the rows are dense (then they are stacked as `WhitenedRows`).

    GTSAM's ``sparseJacobian_`` lists the nonzeros of every row once (columns
    in sorted key order, b last). Native factors (priors, between factors,
    pose factors) have few nonzeros per row, so summing the products of the
    entries of each row (``np.bincount``) is cheaper than stacking their
    mostly-zero dense blocks.
    """
    S, n, m = layout.num_stages, layout.n, layout.m
    S3 = gfg.sparseJacobian_()
    if S3.shape[1] == 0:
        return None
    rows = S3[0].astype(np.int64) - 1
    cols = S3[1].astype(np.int64) - 1
    vals = S3[2]
    keys = sorted(gfg.keys())
    idx = np.searchsorted(layout.keys, np.array(keys, dtype=np.int64))
    kd = layout.dims[idx]
    starts = np.r_[0, np.cumsum(kd)]
    is_b = cols == starts[-1]
    b = np.zeros(int(rows.max()) + 1)
    b[rows[is_b]] = vals[is_b]
    _check_native(vals, b)
    rows, cols, vals = rows[~is_b], cols[~is_b], vals[~is_b]
    order = np.argsort(rows, kind="stable")
    rows, cols, vals = rows[order], cols[order], vals[order]
    nnz = np.bincount(rows, minlength=b.size)
    if int(np.dot(nnz, nnz)) > max_pairs_per_entry * max(rows.size, 1) + 100_000:
        return None
    kidx = np.searchsorted(starts, cols, side="right") - 1
    st = layout.stage[idx][kidx]
    loc = layout.offset[idx][kidx] + cols - starts[kidx]
    out = {"half_bb": 0.5 * float(np.dot(b, b))}
    gv = vals * b[rows]
    chain = st >= 0
    out["g"] = _bincount(st[chain] * n + loc[chain], gv[chain], S * n).reshape(S, n)
    if m:
        out["gb"] = _bincount(loc[~chain], gv[~chain], m)
    # every ordered pair of entries of one row: entry e pairs with row_start[row[e]] + 0..nnz[row[e]]-1
    row_start = np.r_[0, np.cumsum(nnz)[:-1]]
    reps = nnz[rows]
    first = np.repeat(np.arange(rows.size), reps)
    second = row_start[rows[first]] + (np.arange(first.size) - np.repeat(np.cumsum(reps) - reps, reps))
    s1, s2 = st[first], st[second]
    l1, l2 = loc[first], loc[second]
    v = vals[first] * vals[second]
    same = (s1 == s2) & (s1 >= 0)
    up = (s2 == s1 + 1) & (s1 >= 0)
    out["Hd"] = _bincount((s1 * n + l1) * n + l2, v, S * n * n, same).reshape(S, n, n)
    out["Ho"] = _bincount((s1 * n + l1) * n + l2, v, max(S - 1, 0) * n * n, up).reshape(max(S - 1, 0), n, n)
    if m:
        ce = (s1 >= 0) & (s2 < 0)  # chain row, border column (the mirror pair gives E^T's entries: skipped)
        out["E"] = _bincount((s1 * n + l1) * m + l2, v, S * n * m, ce).reshape(S, n, m)
        bb = (s1 < 0) & (s2 < 0)
        out["F"] = _bincount(l1 * m + l2, v, m * m, bb).reshape(m, m)
    bad = (s1 >= 0) & (s2 >= 0) & (np.abs(s1 - s2) > 1)
    if np.any(bad):  # pragma: no cover - the layout was checked against every factor's keys
        raise JlawError("a native factor joins non-adjacent stages of the chain layout")
    return out


def _check_native(A, b):
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise JlawError("a native factor linearized to a non-finite Jacobian (a constrained noise model?)")


def _native_rows(gfg: gtsam.GaussianFactorGraph, dims: dict[int, int]) -> list[WhitenedRows]:
    """Group the linearized native factors by key layout and stack their whitened (A, b) (dense path)."""
    by_layout: dict[tuple, list] = defaultdict(list)
    for i in range(gfg.size()):
        f = gfg.at(i)
        if f is None:  # a factor that linearizes to nothing (e.g. an inactive constraint)
            continue
        keys = tuple(f.keys())
        A, b = f.jacobian()
        by_layout[(tuple(dims[k] for k in keys), A.shape[0])].append((keys, A, b))
    out = []
    for (kdims, _), items in by_layout.items():
        A = np.stack([a for _, a, _ in items])
        b = np.stack([bb for _, _, bb in items])
        _check_native(A, b)
        blocks, diag, col = [], [], 0
        for n in kdims:
            blocks.append(np.ascontiguousarray(A[:, :, col : col + n]))
            diag.append(False)
            col += n
        out.append(WhitenedRows(np.array([k for k, _, _ in items], dtype=np.int64), blocks, diag, b))
    return out


def _bincount(index, weights, size, mask=None):
    """Sums of ``weights`` per ``index`` (optionally only where ``mask``) in an array of ``size`` float64."""
    if mask is not None:
        index, weights = index[mask], weights[mask]
    if index.size == 0:
        return np.zeros(size)
    return np.bincount(index, weights=weights, minlength=size)


class _Accumulator:
    """Sums A_i^T A_j and A_i^T b of row stacks into the blocks of the normal equations (torch, in place).

    ``buffers`` (from an earlier accumulator of the same layout) are zeroed and reused: fresh arrays of tens of
    megabytes per iteration cost page faults."""

    def __init__(self, layout: ChainLayout, buffers: tuple | None = None):
        S, n, m = layout.num_stages, layout.n, layout.m
        self.layout = layout
        if buffers is None:
            z = torch.zeros
            buffers = (
                z((S, n, n), dtype=torch.float64),
                z((max(S - 1, 0), n, n), dtype=torch.float64),
                z((S, n), dtype=torch.float64),
                z((S, n, m), dtype=torch.float64) if m else None,
                z((m, m), dtype=torch.float64) if m else None,
                z(m, dtype=torch.float64) if m else None,
            )
        else:
            for t in buffers:
                if t is not None:
                    t.zero_()
        self.buffers = buffers
        self.Hd, self.Ho, self.g, self.E, self.F, self.gb = buffers
        self.half_bb = 0.0

    def add_sparse(self, parts: dict) -> None:
        self.half_bb += parts["half_bb"]
        for name in ("Hd", "Ho", "g", "E", "F", "gb"):
            if name in parts and getattr(self, name) is not None:
                getattr(self, name).add_(torch.from_numpy(parts[name]))

    def add_rows(self, rows: WhitenedRows) -> None:
        if rows.keys.size == 0:
            return
        lay = self.layout
        idx = np.searchsorted(lay.keys, rows.keys)
        st, off = lay.stage[idx], lay.offset[idx]
        bt = as_tensor(rows.b)
        self.half_bb += 0.5 * float(torch.vdot(bt.flatten(), bt.flatten()))
        A = [as_tensor(a) for a in rows.blocks]
        dg = rows.diag
        sc = [1.0 if d else rows.scale for d in dg]
        k = rows.keys.shape[1]
        for i in range(k):
            gi = A[i] * bt if dg[i] else torch.einsum("bmn,bm->bn", A[i], bt)
            if sc[i] != 1.0:
                gi.mul_(sc[i])
            chain = st[:, i] >= 0
            if np.any(chain):
                _scatter_vec(self.g, st[chain, i], off[chain, i], gi[torch.from_numpy(chain)])
            if self.gb is not None and not np.all(chain):
                nb = ~chain
                _scatter_vec(
                    self.gb[None], np.zeros(int(nb.sum()), dtype=np.int64), off[nb, i], gi[torch.from_numpy(nb)]
                )
            for j in range(i, k):
                self._pair(st, off, A, dg, i, j, sc[i] * sc[j])

    def _pair(self, st, off, A, dg, i, j, alpha):
        si, sj = st[:, i], st[:, j]
        ci, cj = si >= 0, sj >= 0
        # (selected rows, target, stage of the target block, slot whose offsets index rows, slot of the columns)
        cases = [(ci & cj & (si == sj), self.Hd, si, i, j)]
        if i != j:
            cases += [
                (ci & cj & (si == sj), self.Hd, si, j, i),  # the mirror block of a pair within one stage
                (ci & cj & (sj == si + 1), self.Ho, si, i, j),
                (ci & cj & (sj == si - 1), self.Ho, sj, j, i),
            ]
        if self.E is not None:
            cases += [(ci & ~cj, self.E, si, i, j)]
            if i != j:
                cases += [(~ci & cj, self.E, sj, j, i)]
            zero = np.zeros_like(si)
            cases += [(~ci & ~cj, self.F[None], zero, i, j)]
            if i != j:
                cases += [(~ci & ~cj, self.F[None], zero, j, i)]
        for sel, target, stage, a, b in cases:
            if np.any(sel):
                _add_products(target, stage, off[:, a], off[:, b], A[a], dg[a], A[b], dg[b], sel, alpha)

    def result(self) -> NormalEquations:
        lay = self.layout
        for s in np.nonzero(lay.used < lay.n)[0]:  # unused dims of a short stage get a unit diagonal
            u = int(lay.used[s])
            torch.diagonal(self.Hd[s], 0)[u:] = 1.0
        return NormalEquations(
            self.Hd.numpy(),
            self.Ho.numpy(),
            self.g.numpy(),
            self.half_bb,
            None if self.E is None else self.E.numpy(),
            None if self.F is None else self.F.numpy(),
            None if self.gb is None else self.gb.numpy(),
        )


def _scatter_vec(target: torch.Tensor, stage, off, v: torch.Tensor) -> None:
    """target[stage, off:off+p] += v per row (rows of one stage may repeat)."""
    p = v.shape[1]
    n = target.shape[1]
    flat = torch.from_numpy((stage * n + off)[:, None] + np.arange(p)[None, :]).flatten()
    target.view(-1).index_add_(0, flat, v.reshape(-1))


def _add_products(target: torch.Tensor, stage, roff, coff, Ai, di, Aj, dj, sel, alpha: float = 1.0) -> None:
    """target[stage, roff:, coff:] += alpha A_i^T A_j for the rows selected by the mask ``sel``."""
    if not np.all(sel):
        m = np.nonzero(sel)[0]
        mt = torch.from_numpy(m)
        stage, roff, coff = stage[m], roff[m], coff[m]
        Ai, Aj = Ai[mt], Aj[mt]
    p = Ai.shape[1] if di else Ai.shape[2]
    q = Aj.shape[1] if dj else Aj.shape[2]
    r0, c0 = roff[0], coff[0]
    if stage.size > 1 and np.all(np.diff(stage) == 1) and np.all(roff == r0) and np.all(coff == c0):
        # consecutive stages, one layout (a chain's usual case): accumulate in place, no temporary, no scatter
        view = target[stage[0] : stage[-1] + 1, r0 : r0 + p, c0 : c0 + q]
        if di and dj:
            torch.diagonal(view, dim1=1, dim2=2).add_(Ai * Aj, alpha=alpha)
        elif di:
            view.addcmul_(Ai[:, :, None], Aj, value=alpha)
        elif dj:
            view.addcmul_(Ai.mT, Aj[:, None, :], value=alpha)
        else:
            view.baddbmm_(Ai.mT, Aj, alpha=alpha)
        return
    if di and dj:
        P = torch.diag_embed(Ai * Aj)
    elif di:
        P = Ai[:, :, None] * Aj
    elif dj:
        P = Ai.mT * Aj[:, None, :]
    else:
        P = torch.bmm(Ai.mT, Aj)
    if alpha != 1.0:
        P = P * alpha
    # flat indices of every entry of every product block (rows of one stage may repeat: index_add_ sums them)
    R, C = target.shape[1], target.shape[2]
    base = (stage * R + roff) * C + coff
    grid = (np.arange(p)[:, None] * C + np.arange(q)[None, :]).reshape(-1)
    flat = torch.from_numpy((base[:, None] + grid[None, :]).reshape(-1))
    target.view(-1).index_add_(0, flat, P.reshape(-1))


# ---------------------------------------------------------------------------
# The solve


class _Work:
    """Reusable buffers of one system size (fresh 10-100 MB arrays per solve cost page faults)."""

    def __init__(self):
        self.shape = None

    def get(self, S: int, n: int, r: int):
        if self.shape != (S, n, r):
            self.shape = (S, n, r)
            self.W = torch.empty((S, n, n + r), dtype=torch.float64)
            self.L = torch.empty((S, n, n), dtype=torch.float64).mT  # column-major: LAPACK's layout, no copies
            self.PQ = torch.empty((S, n, n + r), dtype=torch.float64)
            self.info = torch.zeros(S, dtype=torch.int32)
        return self.W, self.L, self.PQ, self.info


def solve_block_tridiagonal(
    Hd: np.ndarray,
    Ho: np.ndarray,
    g: np.ndarray,
    lam: float = 0.0,
    work: _Work | None = None,
    deadline: float | None = None,
) -> np.ndarray:
    """Solve ``(H + lam I) X = G`` for a symmetric positive-definite block-tridiagonal H.

    ``Hd`` (S, n, n) are the diagonal blocks, ``Ho`` (S-1, n, n) the blocks
    ``H[s, s+1]``, ``g`` (S, n) or (S, n, r) for r right-hand sides. Block
    Cholesky ``H = L L^T`` with ``L[s+1, s] = W_{s+1}^T``:
    ``L_s L_s^T = H[s, s] - W_s^T W_s`` and ``W_{s+1} = L_s^{-1} H[s, s+1]``;
    the forward substitution ``y_s = L_s^{-1} (g_s - W_s^T y_{s-1})`` rides
    along as extra columns of the same triangular solve, then back
    substitution ``x_s = L_s^{-T} (y_s - W_{s+1} x_{s+1})``. float64 torch on
    the CPU, three small BLAS/LAPACK calls per stage on preallocated views
    (``work`` keeps them between calls). ``Hd`` is damped in place and
    restored exactly. Raises ``numpy.linalg.LinAlgError`` when a pivot block
    is not positive definite, and `OverDeadline` past ``deadline`` (a
    ``time.perf_counter()`` value, checked every 16 stages).
    """
    single = g.ndim == 2
    S, n = g.shape[:2]
    r = 1 if single else g.shape[2]
    W, L, PQ, info = (work or _Work()).get(S, n, r)
    D = torch.from_numpy(Hd) if Hd.flags.writeable and Hd.flags.c_contiguous else torch.from_numpy(np.array(Hd))
    diag = torch.diagonal(D, dim1=1, dim2=2)
    saved = diag.clone() if lam else None
    # W[s] = [H[s, s+1] | rhs_s], solved in place into [W_{s+1} | y_s]
    if S > 1:
        W[:-1, :, :n] = torch.from_numpy(np.ascontiguousarray(Ho, dtype=np.float64))
    W[-1, :, :n] = 0.0
    W[:, :, n:] = torch.from_numpy(np.ascontiguousarray(g, dtype=np.float64)).reshape(S, n, r)
    info.zero_()
    Wl, Wn = W.unbind(0), W[:, :, :n].unbind(0)
    Wr = W[:, :, n].unbind(0) if r == 1 else W[:, :, n:].unbind(0)  # one rhs: vectors (addmv is cheaper)
    Dl, Ll, il = D.unbind(0), L.unbind(0), info.unbind(0)
    chol, solve, addmm, addmv = torch.linalg.cholesky_ex, torch.linalg.solve_triangular, torch.addmm, torch.addmv
    update = addmv if r == 1 else addmm
    try:
        if lam:
            diag.add_(lam)
        for s in range(S):
            if deadline is not None and not s % 16:
                _check_deadline(deadline)
            if s:
                Wp = Wn[s - 1]
                M = addmm(Dl[s], Wp.mT, Wp, alpha=-1.0)
                update(Wr[s], Wp.mT, Wr[s - 1], alpha=-1.0, out=Wr[s])
            else:
                M = Dl[0]
            chol(M, out=(Ll[s], il[s]))
            solve(Ll[s], Wl[s], upper=False, out=Wl[s])
    finally:
        if saved is not None:
            diag.copy_(saved)
    bad = torch.nonzero(info).flatten()
    if bad.numel():
        raise np.linalg.LinAlgError(f"block {int(bad[0])} of the block-tridiagonal system is not positive definite")
    # back substitution x_s = L_s^{-T} (y_s - W_{s+1} x_{s+1}), one multiply-add and one triangular solve per
    # stage, in place in the y columns of W
    Y = W[:, :, n:]
    Yl = Y.unbind(0)
    Yv = W[:, :, n].unbind(0) if r == 1 else Yl
    Ut = L.mT.unbind(0)  # L_s^T, upper
    solve(Ut[S - 1], Yl[S - 1], upper=True, out=Yl[S - 1])
    for s in range(S - 2, -1, -1):
        update(Yv[s], Wn[s], Yv[s + 1], alpha=-1.0, out=Yv[s])
        solve(Ut[s], Yl[s], upper=True, out=Yl[s])
    X = Y.clone()
    x = X.numpy()
    return x[:, :, 0] if single else x


class ChainSystem:
    """The normal equations of a graph in a `ChainLayout` (block-tridiagonal plus border) and their solve.

    Use `ChainSystem.build`, which returns None (and why) when no layout fits.
    """

    def __init__(self, lin: BatchLinearizer, layout: ChainLayout):
        self.lin = lin
        self.layout = layout
        self.vector_groups, self.native = NativeVectorGroup.split(lin.native)
        self.keys = [int(k) for k in layout.keys]
        self.dims = {int(k): int(d) for k, d in zip(layout.keys, layout.dims)}
        self.n, self.m, self.num_stages = layout.n, layout.m, layout.num_stages
        self._work = _Work()
        self._buffers: list = []  # two sets of normal-equation buffers, used in turn

    @classmethod
    def candidates(cls, lin: BatchLinearizer, values: gtsam.Values) -> tuple[list[ChainLayout], str]:
        keys = sorted(lin.keys)
        all_dims = values.dims()
        dims = {k: int(all_dims[k]) for k in keys}
        factor_keys = [tuple(rec.keys) for g in lin.groups for rec in g.records]
        factor_keys += [tuple(lin.native.at(i).keys()) for i in range(lin.native.size())]
        return ChainLayout.find(keys, dims, factor_keys)

    @classmethod
    def build(
        cls, lin: BatchLinearizer, values: gtsam.Values, layout: ChainLayout | None = None
    ) -> tuple[ChainSystem | None, str]:
        """The system of ``lin`` in ``layout`` (default: the first candidate layout), or (None, why)."""
        if layout is None:
            layouts, why = cls.candidates(lin, values)
            if not layouts:
                return None, why
            layout = layouts[0]
        return cls(lin, layout), ""

    def rows(self, values: gtsam.Values, native: bool = True) -> list[WhitenedRows]:
        """Whitened rows of the learned factors (and, with ``native``, of the native ones)."""
        out = []
        for group in self.lin.groups:
            for records, noise, res, jac in jacobian_chunks(group, values):
                out.append(_learned_rows(records, noise, res, jac))
        if native:
            out.extend(g.rows(values) for g in self.vector_groups)
            if self.native.size():
                out.extend(_native_rows(self.native.linearize(values), self.dims))
        return out

    def assemble(self, values: gtsam.Values, deadline: float | None = None) -> NormalEquations:
        """The normal equations at ``values``. Their arrays are reused by the assemble after next (LM needs
        only the current one; copy them to keep more). Past ``deadline`` (checked between chunks of rows):
        `OverDeadline`."""
        reuse = self._buffers.pop(0) if len(self._buffers) == 2 else None
        acc = _Accumulator(self.layout, reuse)
        self._buffers.append(acc.buffers)
        for group in self.lin.groups:
            for records, noise, res, jac in jacobian_chunks(group, values):
                _check_deadline(deadline)
                acc.add_rows(_learned_rows(records, noise, res, jac))
        for vg in self.vector_groups:
            _check_deadline(deadline)
            acc.add_rows(vg.rows(values))
        _check_deadline(deadline)
        if self.native.size():
            gfg = self.native.linearize(values)
            parts = _native_sparse(gfg, self.layout)
            if parts is None:
                for rows in _native_rows(gfg, self.dims):
                    acc.add_rows(rows)
            else:
                acc.add_sparse(parts)
        return acc.result()

    def solve(
        self, eq: NormalEquations, lam: float, deadline: float | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(x of the chain (S, n), x of the border (m,) or None) for ``(H + lam I) x = g``; `OverDeadline`
        past ``deadline``."""
        lay = self.layout
        if not self.m:
            x = solve_block_tridiagonal(eq.Hd, eq.Ho, eq.g, lam, self._work, deadline)
            xb = None
        else:
            R = np.concatenate([eq.g[:, :, None], eq.E], axis=2)  # [g | E]: C^-1 of both in one recursion
            Y = solve_block_tridiagonal(eq.Hd, eq.Ho, R, lam, self._work, deadline)
            _check_deadline(deadline)
            Et = torch.from_numpy(eq.E)
            EtY = torch.einsum("snm,snr->mr", Et, torch.from_numpy(Y)).numpy()  # E^T [y | Y]
            schur = eq.F - EtY[:, 1:]
            schur[np.diag_indices_from(schur)] += lam
            rb = eq.gb - EtY[:, 0]
            Ls, info = torch.linalg.cholesky_ex(torch.from_numpy(schur))
            if int(info):
                raise np.linalg.LinAlgError("the border's Schur complement is not positive definite")
            xb = torch.cholesky_solve(torch.from_numpy(rb)[:, None], Ls)[:, 0].numpy()
            x = Y[:, :, 0] - np.einsum("snm,m->sn", Y[:, :, 1:], xb)
        for s in np.nonzero(lay.used < lay.n)[0]:
            x[s, int(lay.used[s]) :] = 0.0
        return x, xb

    def vector_values(self, x) -> gtsam.VectorValues:
        xc, xb = x
        lay = self.layout
        vv = gtsam.VectorValues()
        for k, s, o, d in zip(self.keys, lay.stage, lay.offset, lay.dims):
            vv.insert(k, xc[s, o : o + d] if s >= 0 else xb[o : o + d])
        return vv
