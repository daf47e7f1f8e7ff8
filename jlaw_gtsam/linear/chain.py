"""Normal equations of chain-structured graphs and their block-tridiagonal solve.

A J-LAW chain (latents z_t, optionally poses x_t, factors between steps t and
t+1 or within step t) has a block-tridiagonal Hessian when the variables of
one time step form one block. GTSAM's general multifrontal solver handles
that structure correctly but slowly for dense latent blocks (it converts
every JacobianFactor to a Hessian with Eigen kernels and cannot see that half
of the blocks are scaled identities). Here the whitened rows are kept as
dense or diagonal blocks, the normal equations are summed per step with
batched BLAS calls, and the system is solved by a block Cholesky recursion in
torch (float64).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name
from jlaw_gtsam.linear.linearizer import BatchLinearizer, NoiseBatch, as_tensor, jacobian_chunks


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
    blocks, diag = [], []
    for J in jac:
        if noise.R is None and _is_identity_stack(J):
            d = noise.inv_sigma if sw is None else noise.inv_sigma * sw[:, None]
            blocks.append(np.ascontiguousarray(d, dtype=np.float64))
            diag.append(True)
        else:
            A = noise.whiten_jacobian(J)
            blocks.append(A if sw is None else A * sw[:, None, None])
            diag.append(False)
    b = -wr if sw is None else -(wr * sw[:, None])
    keys = np.array([rec.keys for rec in records], dtype=np.int64)
    return WhitenedRows(keys, blocks, diag, b)


def _diagonal_blocks(A: np.ndarray) -> bool:
    """Every (m, m) block of the (B, m, m) stack is diagonal."""
    return np.count_nonzero(A) == np.count_nonzero(np.diagonal(A, axis1=1, axis2=2))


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
    for (kdims, m), items in by_layout.items():
        A = np.stack([a for _, a, _ in items])
        b = np.stack([bb for _, _, bb in items])
        _check_native(A, b)
        blocks, diag, col = [], [], 0
        for n in kdims:
            Ai = A[:, :, col : col + n]
            col += n
            if n == m and _diagonal_blocks(Ai):
                blocks.append(np.ascontiguousarray(np.diagonal(Ai, axis1=1, axis2=2)))
                diag.append(True)
            else:
                blocks.append(np.ascontiguousarray(Ai))
                diag.append(False)
        out.append(WhitenedRows(np.array([k for k, _, _ in items], dtype=np.int64), blocks, diag, b))
    return out


def _check_native(A, b):
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise JlawError("a native factor linearized to a non-finite Jacobian (a constrained noise model?)")


def _native_sparse(
    gfg: gtsam.GaussianFactorGraph,
    dims: dict[int, int],
    stage_of: dict[int, int],
    offset: dict[int, int],
    S: int,
    n: int,
    max_pairs_per_entry: int = 32,
):
    """Normal equations (Hd, Ho, g, 0.5||b||^2) of the native linear factors, from their nonzeros.

    GTSAM's ``sparseJacobian_`` lists the nonzeros of every row once (columns
    in sorted key order, b last). Native J-LAW factors (priors, between
    factors, pose factors) have few nonzeros per row, so summing the products
    of the entries of each row (``np.bincount``) is cheaper than stacking their
    mostly-zero dense blocks. Returns None when the rows are dense.
    """
    S3 = gfg.sparseJacobian_()
    if S3.shape[1] == 0:
        return None
    rows = S3[0].astype(np.int64) - 1
    cols = S3[1].astype(np.int64) - 1
    vals = S3[2]
    keys = sorted(gfg.keys())
    kd = np.array([dims[k] for k in keys], dtype=np.int64)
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
    st = np.array([stage_of[k] for k in keys], dtype=np.int64)[kidx]
    loc = np.array([offset[k] for k in keys], dtype=np.int64)[kidx] + cols - starts[kidx]
    g = _bincount(st * n + loc, vals * b[rows], S * n).reshape(S, n)
    # every ordered pair of entries of one row: entry e pairs with row_start[row[e]] + 0..nnz[row[e]]-1
    row_start = np.r_[0, np.cumsum(nnz)[:-1]]
    reps = nnz[rows]
    first = np.repeat(np.arange(rows.size), reps)
    second = row_start[rows[first]] + (np.arange(first.size) - np.repeat(np.cumsum(reps) - reps, reps))
    s1, s2 = st[first], st[second]
    v = vals[first] * vals[second]
    flat = s1 * n * n + loc[first] * n + loc[second]
    same, up = s1 == s2, s2 == s1 + 1
    Hd = _bincount(flat[same], v[same], S * n * n).reshape(S, n, n)
    Ho = _bincount(flat[up], v[up], max(S - 1, 0) * n * n).reshape(max(S - 1, 0), n, n)
    return Hd, Ho, g, 0.5 * float(np.dot(b, b))


def _bincount(index, weights, size):
    """Sums of ``weights`` per ``index`` in an array of ``size`` float64 (zeros when nothing is summed)."""
    if index.size == 0:
        return np.zeros(size)
    return np.bincount(index, weights=weights, minlength=size)


def _gram(Ai, di, Aj, dj):
    """A_i^T A_j for a stack, C-contiguous: (B, n_i) if both blocks are diagonal, else (B, n_i, n_j)."""
    ti, tj = as_tensor(Ai), as_tensor(Aj)
    if di and dj:
        return (ti * tj).numpy(), True
    if di:  # diag(Ai) A_j
        out = (ti[:, :, None] * tj).contiguous()
    elif dj:  # A_i^T diag(Aj)
        out = (ti.mT * tj[:, None, :]).contiguous()
    else:
        out = torch.bmm(ti.mT, tj)
    return out.numpy(), False


def _add_products(target, stage, roff, coff, Ai, di, Aj, dj, sel):
    """target[stage, roff:, coff:] += A_i^T A_j for the rows of the stack selected by the mask ``sel``."""
    if not np.all(sel):
        m = np.nonzero(sel)[0]
        stage, roff, coff = stage[m], roff[m], coff[m]
        Ai, Aj = Ai[m], Aj[m]
    p = Ai.shape[1] if di else Ai.shape[2]
    q = Aj.shape[1] if dj else Aj.shape[2]
    r0, c0 = roff[0], coff[0]
    if stage.size > 1 and np.all(np.diff(stage) == 1) and np.all(roff == r0) and np.all(coff == c0):
        # consecutive steps, one layout (a chain's usual case): accumulate in place, no temporary, no scatter
        view = torch.from_numpy(target)[stage[0] : stage[-1] + 1, r0 : r0 + p, c0 : c0 + q]
        ti, tj = as_tensor(Ai), as_tensor(Aj)
        if di and dj:
            torch.diagonal(view, dim1=1, dim2=2).add_(ti * tj)
        elif di:
            view.addcmul_(ti[:, :, None], tj)
        elif dj:
            view.addcmul_(ti.mT, tj[:, None, :])
        else:
            view.baddbmm_(ti.mT, tj)
        return
    P, pd = _gram(Ai, di, Aj, dj)
    _scatter(target, stage, roff, coff, P, pd)


def _rounds(stage: np.ndarray):
    """Index sets into ``stage`` in which no stage repeats (so fancy-indexed ``+=`` adds every term)."""
    if np.unique(stage).size == stage.size:
        yield np.arange(stage.size)
        return
    order = np.argsort(stage, kind="stable")
    s = stage[order]
    first = np.r_[0, np.nonzero(np.diff(s))[0] + 1]
    run_start = np.repeat(first, np.diff(np.r_[first, s.size]))
    occurrence = np.arange(s.size) - run_start
    for k in range(int(occurrence.max()) + 1):
        yield order[occurrence == k]


def _scatter(target, stage, roff, coff, P, diag, transpose=False):
    """target[stage, roff:roff+p, coff:coff+q] += P (or P^T), per row of the stack."""
    for sel in _rounds(stage):
        s, r, c, Q = stage[sel], roff[sel], coff[sel], P[sel]
        if diag:
            k = np.arange(Q.shape[1])
            target[s[:, None], r[:, None] + k, c[:, None] + k] += Q
            continue
        if transpose:
            Q = np.swapaxes(Q, 1, 2)
        p, q = Q.shape[1], Q.shape[2]
        if np.all(r == r[0]) and np.all(c == c[0]):
            if s.size > 1 and np.all(np.diff(s) == 1):  # consecutive steps: a slice, added in place
                target[s[0] : s[-1] + 1, r[0] : r[0] + p, c[0] : c[0] + q] += Q
            else:
                target[s, r[0] : r[0] + p, c[0] : c[0] + q] += Q
        else:
            rows = r[:, None, None] + np.arange(p)[None, :, None]
            cols = c[:, None, None] + np.arange(q)[None, None, :]
            target[s[:, None, None], rows, cols] += Q


@dataclass
class NormalEquations:
    """``H = A^T A`` as diagonal blocks (S, n, n) and super-diagonal blocks (S-1, n, n), ``g = A^T b``."""

    Hd: np.ndarray
    Ho: np.ndarray
    g: np.ndarray
    half_bb: float  # 0.5 ||b||^2, the linear error at delta = 0

    def model_decrease(self, x: np.ndarray) -> float:
        """0.5||b||^2 - 0.5||A x - b||^2 = g.x - 0.5 x^T H x: the decrease the linear model predicts."""
        xt = torch.from_numpy(np.ascontiguousarray(x))[:, :, None]
        quad = float(torch.vdot(xt.flatten(), torch.bmm(torch.from_numpy(self.Hd), xt).flatten()))
        if len(self.Ho):  # x^T H x = sum_s x_s^T Hd_s x_s + 2 sum_s x_s^T Ho_s x_{s+1}
            quad += 2.0 * float(torch.vdot(xt[:-1].flatten(), torch.bmm(torch.from_numpy(self.Ho), xt[1:]).flatten()))
        return float(np.vdot(self.g, x)) - 0.5 * quad


def solve_block_tridiagonal(Hd: np.ndarray, Ho: np.ndarray, g: np.ndarray, lam: float = 0.0) -> np.ndarray:
    """Solve ``(H + lam I) x = g`` for a symmetric positive-definite block-tridiagonal H.

    ``Hd`` (S, n, n) are the diagonal blocks, ``Ho`` (S-1, n, n) the blocks
    ``H[s, s+1]``, ``g`` (S, n). Block Cholesky ``H = L L^T`` with
    ``L[s+1, s] = W_{s+1}^T``: ``L_s L_s^T = H[s, s] - W_s^T W_s`` and
    ``W_{s+1} = L_s^{-1} H[s, s+1]``; the forward substitution
    ``y_s = L_s^{-1} (g_s - W_s^T y_{s-1})`` rides along as an extra column of
    the same triangular solve, then back substitution
    ``x_s = L_s^{-T} (y_s - W_{s+1} x_{s+1})``. float64 torch on the CPU,
    ~7 small BLAS/LAPACK calls per step. Raises ``numpy.linalg.LinAlgError``
    when a pivot block is not positive definite.
    """
    S, n = g.shape
    # DG[s] = [H[s, s] + lam I | g_s]: the elimination of step s-1 updates both with one multiply-add
    DG = torch.empty((S, n, n + 1), dtype=torch.float64)
    DG[:, :, :n] = torch.from_numpy(np.ascontiguousarray(Hd, dtype=np.float64))
    if lam:
        torch.diagonal(DG[:, :, :n], dim1=1, dim2=2).add_(lam)
    DG[:, :, n] = torch.from_numpy(np.ascontiguousarray(g, dtype=np.float64))
    aug = torch.zeros((S, n, n + 1), dtype=torch.float64)  # [H[s, s+1] | r_s], solved into [W_{s+1} | y_s]
    if S > 1:
        aug[:-1, :, :n] = torch.from_numpy(np.ascontiguousarray(Ho, dtype=np.float64))
    L = [None] * S
    WY = [None] * S
    infos = []
    solve, addmm, chol = torch.linalg.solve_triangular, torch.addmm, torch.linalg.cholesky_ex
    for s in range(S):
        MR = DG[s] if not s else addmm(DG[s], WY[s - 1][:, :n].mT, WY[s - 1], alpha=-1.0)  # [M_s | r_s]
        L[s], info = chol(MR[:, :n])
        infos.append(info)
        a = aug[s]
        a[:, n] = MR[:, n]
        WY[s] = solve(L[s], a, upper=False)
    bad = torch.nonzero(torch.stack(infos)).flatten()
    if bad.numel():
        raise np.linalg.LinAlgError(f"block {int(bad[0])} of the block-tridiagonal system is not positive definite")
    # back substitution x_s = L_s^{-T} y_s - (L_s^{-T} W_{s+1}) x_{s+1}: both products in one batched solve,
    # then one small multiply-add per step
    PQ = solve(torch.stack(L).mT, torch.stack(WY), upper=True)  # (S, n, n+1) = [P_s | q_s]
    x = torch.empty((S, n), dtype=torch.float64)
    x[S - 1] = PQ[S - 1, :, n]
    addmv = torch.addmv
    for s in range(S - 2, -1, -1):
        x[s] = addmv(PQ[s, :, n], PQ[s, :, :n], x[s + 1], alpha=-1.0)
    return x.numpy()


def _stage_index(key: int) -> int:
    return int(gtsam.Symbol(key).index())


class ChainSystem:
    """The block-tridiagonal normal equations of a chain-structured graph.

    Variables are grouped into stages by the index of their key (``X(t)`` and
    ``Z(t)`` form stage t); stages are numbered by rank, so gaps in the
    indices do not matter. Use `ChainSystem.build`, which returns None (and
    why) when some factor joins stages that are not adjacent, e.g. a loop
    closure or a landmark seen at several times.
    """

    def __init__(self, lin: BatchLinearizer, keys: list[int], stage_of: dict[int, int], dims: dict[int, int]):
        self.lin = lin
        self.keys = keys
        self.dims = dims
        self.num_stages = 1 + max(stage_of.values())
        offset: dict[int, int] = {}
        used = [0] * self.num_stages
        for k in sorted(keys):
            s = stage_of[k]
            offset[k] = used[s]
            used[s] += dims[k]
        self.stage_of, self.offset = stage_of, offset
        self.n = max(used)
        self._sorted = np.array(sorted(keys), dtype=np.int64)
        self._stage_arr = np.array([stage_of[k] for k in self._sorted], dtype=np.int64)
        self._offset_arr = np.array([offset[k] for k in self._sorted], dtype=np.int64)
        self.pad = [(s, u) for s, u in enumerate(used) if u < self.n]  # unused dims get a unit diagonal

    @classmethod
    def build(cls, lin: BatchLinearizer, values: gtsam.Values) -> tuple[ChainSystem | None, str]:
        keys = sorted(lin.keys)
        if not keys:
            return None, "the graph has no variables"
        ranks = {idx: r for r, idx in enumerate(sorted({_stage_index(k) for k in keys}))}
        stage_of = {k: ranks[_stage_index(k)] for k in keys}
        factor_keys = [rec.keys for g in lin.groups for rec in g.records]
        factor_keys += [tuple(lin.native.at(i).keys()) for i in range(lin.native.size())]
        for fk in factor_keys:
            st = [stage_of[k] for k in fk]
            if st and max(st) - min(st) > 1:
                names = ", ".join(key_name(k) for k in fk)
                return None, f"a factor joins non-adjacent steps ({names}), so the system is not block-tridiagonal"
        all_dims = values.dims()
        dims = {k: int(all_dims[k]) for k in keys}
        return cls(lin, keys, stage_of, dims), ""

    def rows(self, values: gtsam.Values, native: bool = True) -> list[WhitenedRows]:
        """Whitened rows of the learned factors (and, with ``native``, of the native ones)."""
        out = []
        for group in self.lin.groups:
            for records, noise, res, jac in jacobian_chunks(group, values):
                out.append(_learned_rows(records, noise, res, jac))
        if native:
            out.extend(_native_rows(self.lin.native.linearize(values), self.dims))
        return out

    def assemble(self, values: gtsam.Values) -> NormalEquations:
        S, n = self.num_stages, self.n
        rows_list = self.rows(values, native=False)
        sparse = None
        if self.lin.native.size():
            gfg = self.lin.native.linearize(values)
            sparse = _native_sparse(gfg, self.dims, self.stage_of, self.offset, S, n)
            if sparse is None:
                rows_list.extend(_native_rows(gfg, self.dims))
        if sparse is None:
            Hd, Ho, g, half_bb = np.zeros((S, n, n)), np.zeros((max(S - 1, 0), n, n)), np.zeros((S, n)), 0.0
        else:
            Hd, Ho, g, half_bb = sparse
        for rows in rows_list:
            if rows.keys.size == 0:
                continue
            idx = np.searchsorted(self._sorted, rows.keys)
            st, off = self._stage_arr[idx], self._offset_arr[idx]
            half_bb += 0.5 * float(np.vdot(rows.b, rows.b))
            k = rows.keys.shape[1]
            A, dg = rows.blocks, rows.diag
            for i in range(k):
                if dg[i]:
                    gi = A[i] * rows.b
                else:
                    gi = torch.bmm(as_tensor(A[i]).mT, as_tensor(rows.b)[:, :, None])[:, :, 0].numpy()
                _scatter(g[:, :, None], st[:, i], off[:, i], np.zeros_like(off[:, i]), gi[:, :, None], False)
                for j in range(i, k):
                    si, sj = st[:, i], st[:, j]
                    # (rows selected, target, step of the block, slot of its rows, slot of its columns)
                    cases = [(si == sj, Hd, si, i, j)]
                    if i != j:
                        cases += [
                            (si == sj, Hd, si, j, i),  # the mirror block of a pair within one step
                            (sj == si + 1, Ho, si, i, j),
                            (sj == si - 1, Ho, sj, j, i),
                        ]
                    for sel, target, stage, a, b in cases:
                        if np.any(sel):
                            _add_products(target, stage, off[:, a], off[:, b], A[a], dg[a], A[b], dg[b], sel)
        for s, u in self.pad:
            idx = np.arange(u, n)
            Hd[s, idx, idx] = 1.0
        return NormalEquations(Hd, Ho, g, half_bb)

    def solve(self, eq: NormalEquations, lam: float) -> np.ndarray:
        x = solve_block_tridiagonal(eq.Hd, eq.Ho, eq.g, lam)
        for s, u in self.pad:
            x[s, u:] = 0.0
        return x

    def vector_values(self, x: np.ndarray) -> gtsam.VectorValues:
        vv = gtsam.VectorValues()
        for k in self.keys:
            s, o = self.stage_of[k], self.offset[k]
            vv.insert(k, x[s, o : o + self.dims[k]])
        return vv
