"""Forward-mode Jacobians of small torch networks by a traced, hand-written tangent pass (no torch.func).

Why: the first ``torch.func.jvp`` in a process imports ``torch._dynamo`` (and
sympy, ``torch.fx.experimental.symbolic_shapes`` ...): 3-5 s on the shared
machine of docs/benchmarks.md, paid by every fresh process (each ``jlaw``
command, each worker of ``map_windows``). And ``vmap(jvp)`` runs the forward
pass D times over dual tensors; for an MLP the Jacobian is a few GEMMs.

What: `TangentTracer` traces a network once with ``torch.fx.symbolic_trace``
(``torch.fx`` comes with ``import torch``; a trace takes a few ms) and
interprets the graph carrying (value, tangent) pairs. A tangent is laid out as
``(Bt, K, *value.shape[1:])`` with ``Bt`` either the batch size B or 1: a
tangent that does not depend on the sample (the identity directions of an
input, and after a Linear ``W[:, cols]^T``) stays broadcast, so the first
Linear of an MLP costs nothing and the others are plain GEMMs on ``(B*K, n)``
views. Supported: Linear, elementwise activations (tanh, sigmoid, ReLU, GELU,
SiLU, softplus, ELU, leaky ReLU, exp, sin, cos), + - * / and negation,
``cat``, slicing of the non-batch dimensions, flatten / reshape / view of the
non-batch dimensions, identity-like modules (Identity, Flatten, Dropout in
eval mode), LayerNorm over the last axis, ``.to(dtype)``, and input checks
marked ``jlaw_value_check`` and wrapped with ``torch.fx.wrap`` (run on the
values; models/predictor.py). Anything else makes the tracer report "unsupported" and the caller
keeps its exact ``vmap(jvp)`` path (`jlaw_gtsam.factors.evaluation.jvp_columns`).

Guard: ``torch.fx`` bakes plain Python attributes read in ``forward`` (a
``self.decay`` float, a flag) into the traced graph as constants. Every call
therefore compares the traced forward value with the network's own output
(computed anyway for the residual; one forward, ~1/D of the tangent pass) and,
on any difference, traces again once; if they still differ the network is
marked unsupported and the exact path is used from then on.
"""

from __future__ import annotations

import math
import operator
import weakref
from collections.abc import Callable
from typing import Any

import torch
import torch.fx
from torch import nn
from torch.nn import functional as F


class Unsupported(Exception):
    """The traced graph has an op this module does not differentiate."""


# ---------------------------------------------------------------------------
# Elementwise activations: derivative f'(x) given x and y = f(x) (whichever is cheaper)


def _gelu_d(x, y, approximate="none"):
    if approximate == "tanh":
        c = math.sqrt(2.0 / math.pi)
        t = torch.tanh(c * (x + 0.044715 * x**3))
        return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3 * 0.044715 * x * x)
    cdf = 0.5 * (1.0 + torch.erf(x * (1.0 / math.sqrt(2.0))))
    pdf = torch.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))
    return cdf + x * pdf


def _silu_d(x, y):
    s = torch.sigmoid(x)
    return s * (1.0 + x * (1.0 - s))


def _softplus_d(x, y, beta=1.0, threshold=20.0):
    bx = beta * x
    return torch.where(bx > threshold, torch.ones_like(x), torch.sigmoid(bx))


def _elu_d(x, y, alpha=1.0):
    return torch.where(x > 0, torch.ones_like(x), y + alpha)


def _leaky_d(x, y, negative_slope=0.01):
    return torch.where(x > 0, torch.ones_like(x), torch.full_like(x, negative_slope))


def _relu_d(x, y):
    return (x > 0).to(x.dtype)  # torch's own derivative at 0 is 0 too


#: derivative by module class (exact type), each (module, x, y) -> f'(x)
_ACT_MODULES: dict[type, Callable] = {
    nn.Tanh: lambda m, x, y: 1.0 - y * y,
    nn.Sigmoid: lambda m, x, y: y * (1.0 - y),
    nn.ReLU: lambda m, x, y: _relu_d(x, y),
    nn.GELU: lambda m, x, y: _gelu_d(x, y, m.approximate),
    nn.SiLU: lambda m, x, y: _silu_d(x, y),
    nn.Softplus: lambda m, x, y: _softplus_d(x, y, m.beta, m.threshold),
    nn.ELU: lambda m, x, y: _elu_d(x, y, m.alpha),
    nn.LeakyReLU: lambda m, x, y: _leaky_d(x, y, m.negative_slope),
}
_IDENTITY_MODULES = (nn.Identity, nn.Dropout, nn.Flatten)  # Dropout: eval mode only (checked when built)

#: the same for functions: function -> derivative(x, y, *args, **kwargs)
_ACT_FUNCS: dict[Any, Callable] = {
    torch.tanh: lambda x, y: 1.0 - y * y,
    torch.sigmoid: lambda x, y: y * (1.0 - y),
    torch.relu: _relu_d,
    F.relu: lambda x, y, inplace=False: _relu_d(x, y),
    F.gelu: lambda x, y, approximate="none": _gelu_d(x, y, approximate),
    F.silu: lambda x, y, inplace=False: _silu_d(x, y),
    F.softplus: lambda x, y, beta=1.0, threshold=20.0: _softplus_d(x, y, beta, threshold),
    F.elu: lambda x, y, alpha=1.0, inplace=False: _elu_d(x, y, alpha),
    F.leaky_relu: lambda x, y, negative_slope=0.01, inplace=False: _leaky_d(x, y, negative_slope),
    torch.exp: lambda x, y: y,
    torch.sin: lambda x, y: torch.cos(x),
    torch.cos: lambda x, y: -torch.sin(x),
}
_ACT_METHODS = {
    "tanh": torch.tanh,
    "sigmoid": torch.sigmoid,
    "relu": torch.relu,
    "exp": torch.exp,
    "sin": torch.sin,
    "cos": torch.cos,
}
_BINARY = {
    operator.add: "add",
    operator.sub: "sub",
    operator.mul: "mul",
    operator.truediv: "div",
    torch.add: "add",
    torch.sub: "sub",
    torch.mul: "mul",
    torch.div: "div",
    operator.neg: "neg",
}
_METHOD_BINARY = {"add": operator.add, "sub": operator.sub, "mul": operator.mul, "div": operator.truediv}
_SHAPE_METHODS = ("reshape", "view", "flatten", "contiguous")


# ---------------------------------------------------------------------------
# Tangent algebra. The tangent of a value v of shape (B, *s) is None (zero) or a tensor (Bt, K, *s), Bt in {1, B}.


class _Scaled:
    """The tangent ``d[:, None, :] * base`` of an elementwise op on a broadcast tangent ``base`` (1, K, H),
    left unmaterialized: a Linear after it computes ``d @ Q`` with ``Q[h, (k, j)] = base[k, h] W[j, h]``, one
    GEMM without the (B, K, H) temporary (the first hidden layer of an MLP with identity directions)."""

    __slots__ = ("d", "base")

    def __init__(self, d: torch.Tensor, base: torch.Tensor):
        self.d, self.base = _cast(d, base), base

    def materialize(self) -> torch.Tensor:
        return self.d.unsqueeze(1) * self.base

    def linear(self, weight: torch.Tensor) -> torch.Tensor:
        K, H = self.base.shape[1], self.base.shape[2]
        Q = self.base[0][:, None, :] * _cast(weight, self.base)[None, :, :]  # (K, out, H)
        return (self.d @ Q.reshape(K * weight.shape[0], H).T).reshape(self.d.shape[0], K, weight.shape[0])


def _cast(f, t):
    """``f`` (a value-side factor) in the dtype of the tangent ``t``: tangents may run in a lower precision
    than the values (`TANGENT_DTYPE_ATTR`); a plain product would promote them back."""
    if isinstance(f, torch.Tensor) and isinstance(t, torch.Tensor) and f.is_floating_point() and f.dtype != t.dtype:
        return f.to(t.dtype)
    return f


def _scale(t, d):
    """Tangent of an elementwise op with derivative d (shape of the value)."""
    if t is None:
        return None
    if isinstance(t, _Scaled):
        t = t.materialize()
    d = _cast(d, t)
    if t.shape[0] == 1 and d.ndim == 2 and d.shape[0] > 1 and t.ndim == 3:
        return _Scaled(d, t)
    return d.unsqueeze(1) * t


def _mat(t):
    return t.materialize() if isinstance(t, _Scaled) else t


def _add(t1, t2):
    if t1 is None:
        return t2
    if t2 is None:
        return t1
    return t1 + t2


def _unsqueeze_like(other, ref):
    """``other`` as a factor on tangents of ``ref``: batched values get the K axis, constants broadcast."""
    if isinstance(other, torch.Tensor) and other.ndim >= 1 and isinstance(ref, torch.Tensor) and other.ndim == ref.ndim:
        return other.unsqueeze(1)
    if isinstance(other, torch.Tensor) and isinstance(ref, torch.Tensor) and other.ndim >= ref.ndim:
        raise Unsupported("broadcast of a batched value")
    return other  # a scalar or a lower-rank constant (broadcasts over the trailing dims)


def _binary(fn, x, tx, y, ty, batch):
    if fn is operator.neg:
        return -x, (None if tx is None else -tx)
    for v, t in ((x, tx), (y, ty)):
        if t is not None and not (isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == batch):
            raise Unsupported("a tangent on an unbatched value")
    if isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor):
        if tx is not None and ty is not None and x.shape != y.shape:
            raise Unsupported("broadcasting between two variable operands")
        if (tx is not None and y.ndim > x.ndim) or (ty is not None and x.ndim > y.ndim):
            raise Unsupported("an operand of higher rank")
    name = _BINARY[fn]
    out = fn(x, y)
    if tx is None and ty is None:
        return out, None
    if name == "add":
        return out, _add(tx, ty)
    if name == "sub":
        return out, _add(tx, None if ty is None else -ty)
    if name == "mul":
        a = None if tx is None else tx * _cast(_unsqueeze_like(y, x), tx)
        b = None if ty is None else ty * _cast(_unsqueeze_like(x, y), ty)
        return out, _add(a, b)
    # d(x / y) = dx / y - x dy / y^2
    a = None if tx is None else tx / _cast(_unsqueeze_like(y, x), tx)
    b = None if ty is None else -ty * _cast(_unsqueeze_like(x / (y * y), y), ty)
    return out, _add(a, b)


def _cat_tangent(vs, ts, dim, y):
    if dim < 0:
        dim += y.ndim
    if dim == 0:
        raise Unsupported("cat along the batch dimension")
    K = next(t.shape[1] for t in ts if t is not None)
    Bt = max(t.shape[0] for t in ts if t is not None)
    dtype = next(t.dtype for t in ts if t is not None)
    parts = []
    for v, t in zip(vs, ts):
        if t is None:
            parts.append(torch.zeros((Bt, K, *v.shape[1:]), dtype=dtype, device=y.device))
        else:
            parts.append(t.expand(Bt, *t.shape[1:]))
    return torch.cat(parts, dim + 1)


def _reshape_tangent(x, y, tx):
    if tx is None:
        return None
    if y.ndim == 0 or y.shape[0] != x.shape[0]:
        raise Unsupported("reshape across the batch dimension")
    return tx.reshape(tx.shape[0], tx.shape[1], *y.shape[1:])


def _index_tangent(tx, idx):
    if tx is None:
        return None
    if not isinstance(idx, tuple):
        idx = (idx,)
    if any(i is Ellipsis or i is None or isinstance(i, torch.Tensor | list) for i in idx):
        raise Unsupported("advanced indexing")
    if not idx or idx[0] != slice(None):
        raise Unsupported("indexing the batch dimension")
    return tx[(slice(None), slice(None)) + idx[1:]]


def _map(a, f):
    if isinstance(a, list | tuple):
        return type(a)(f(x) for x in a)
    if isinstance(a, slice):
        return slice(f(a.start), f(a.stop), f(a.step))
    return a


class TangentTracer:
    """A traced network and a forward-mode interpreter over its fx graph (see the module docstring)."""

    def __init__(self, module: nn.Module, gm: torch.fx.GraphModule):
        self.module = module
        self.gm = gm
        self.modules = dict(gm.named_modules())
        self.nodes = list(gm.graph.nodes)
        self.placeholders = [n for n in self.nodes if n.op == "placeholder"]
        # the nodes whose last reader is each node: `run` drops their (value, tangent) once it has run, so a
        # deep or repeated network (a raw-step predictor composed five times) holds a few (B, K, width)
        # tangents at a time, not one per node
        last_reader: dict[torch.fx.Node, torch.fx.Node] = {}
        for n in self.nodes:
            for u in n.all_input_nodes:
                last_reader[u] = n
        self.release: dict[torch.fx.Node, list[torch.fx.Node]] = {}
        for u, n in last_reader.items():
            self.release.setdefault(n, []).append(u)
        self.peak_live = 0  # the most (value, tangent) pairs one `run` held at once (tests/factors/test_jacobians.py)

    @classmethod
    def build(cls, module: nn.Module, example_args: tuple) -> TangentTracer | None:
        """Trace ``module``; None when it cannot be traced, uses an unsupported op, or the trace disagrees
        with the module's own forward on ``example_args``."""
        if not isinstance(module, nn.Module) or any(m.training for m in module.modules()):
            return None
        try:
            gm = torch.fx.symbolic_trace(module)
        except Exception:  # noqa: BLE001 - data-dependent control flow, untraceable Python: keep the exact path
            return None
        tracer = cls(module, gm)
        if not tracer._supported() or len(tracer.placeholders) != len(example_args):
            return None
        try:
            with torch.no_grad():
                ref = module(*example_args)
            out, _ = tracer.run(example_args, None, None)
        except Exception:  # noqa: BLE001 - anything the interpreter does not handle
            return None
        return tracer if _same(out, ref) else None

    def _supported(self) -> bool:
        for n in self.nodes:
            if n.op in ("placeholder", "output", "get_attr"):
                continue
            if n.op == "call_module":
                m = self.modules[n.target]
                if isinstance(m, nn.Linear) or type(m) in _ACT_MODULES:
                    continue
                if isinstance(m, nn.LayerNorm) and len(m.normalized_shape) == 1:
                    continue
                if isinstance(m, _IDENTITY_MODULES) and not (isinstance(m, nn.Flatten) and m.start_dim != 1):
                    continue
                return False
            if n.op == "call_function":
                if n.target in _BINARY:
                    if n.kwargs:
                        return False  # e.g. torch.add(x, y, alpha=...)
                    continue
                if n.target in _ACT_FUNCS or n.target in (
                    torch.cat,
                    torch.concat,
                    F.linear,
                    operator.getitem,
                    torch.flatten,
                ):
                    continue
                if n.target is getattr and n.args[1] in ("shape", "dtype", "device"):
                    continue
                if getattr(n.target, "jlaw_value_check", False):  # an input check wrapped as a torch.fx leaf
                    continue
                return False
            if n.op == "call_method":
                if n.target in _ACT_METHODS or n.target in _METHOD_BINARY or n.target in _SHAPE_METHODS:
                    continue
                if n.target in ("neg", "__getitem__", "size", "to"):
                    continue
                return False
            return False
        return True

    def run(self, args: tuple, wrt: int | None, tangent: torch.Tensor | None) -> tuple[Any, torch.Tensor | None]:
        """The output and its tangent w.r.t. argument ``wrt`` along ``tangent`` ((Bt, K, *arg.shape[1:])).

        With ``wrt=None`` only the value is computed. Raises `Unsupported` for a case the tangent algebra
        does not cover (the caller then uses the exact path).
        """
        env: dict[torch.fx.Node, tuple] = {}
        batch = args[0].shape[0]
        for i, ph in enumerate(self.placeholders):
            env[ph] = (args[i], tangent if i == wrt else None)

        def val(a):
            return env[a][0] if isinstance(a, torch.fx.Node) else _map(a, val)

        def tan(a):  # materialized (what every rule but Linear's expects)
            if not isinstance(a, torch.fx.Node):
                return None
            t = env[a][1]
            if isinstance(t, _Scaled):
                t = t.materialize()
                env[a] = (env[a][0], t)
            return t

        def tan_raw(a):
            return env[a][1] if isinstance(a, torch.fx.Node) else None

        with torch.no_grad():
            for n in self.nodes:
                op, a = n.op, n.args
                if op == "placeholder":
                    continue
                if op == "output":
                    return val(a[0]), tan(a[0])
                if op == "get_attr":
                    obj = self.gm
                    for part in n.target.split("."):
                        obj = getattr(obj, part)
                    env[n] = (obj, None)
                elif op == "call_module":
                    m = self.modules[n.target]
                    tx = tan_raw(a[0]) if isinstance(m, nn.Linear) else tan(a[0])
                    env[n] = self._module(m, val(a[0]), tx)
                elif op == "call_method":
                    env[n] = self._method(n, val, tan, batch)
                elif n.target is F.linear:
                    env[n] = self._function(n, val, tan_raw, batch)
                else:
                    env[n] = self._function(n, val, tan, batch)
                self.peak_live = max(self.peak_live, len(env))
                for u in self.release.get(n, ()):
                    del env[u]
        raise Unsupported("no output node")

    @staticmethod
    def _module(m, x, tx):
        if isinstance(m, nn.Linear):
            return F.linear(x, m.weight, m.bias), _linear_tangent(tx, m.weight)
        if isinstance(m, nn.Flatten):
            y = torch.flatten(x, 1, m.end_dim)
            return y, _reshape_tangent(x, y, tx)
        if isinstance(m, _IDENTITY_MODULES):
            return x, tx
        if isinstance(m, nn.LayerNorm):
            return _layer_norm(m, x, tx)
        y = m(x)
        return y, (None if tx is None else _scale(tx, _ACT_MODULES[type(m)](m, x, y)))

    @staticmethod
    def _method(n, val, tan, batch):
        a, target = n.args, n.target
        self_v, self_t = val(a[0]), tan(a[0])
        rest = tuple(val(x) for x in a[1:])
        kw = {k: val(v) for k, v in n.kwargs.items()}
        if target in _ACT_METHODS:
            fn = _ACT_METHODS[target]
            y = fn(self_v)
            return y, (None if self_t is None else _scale(self_t, _ACT_FUNCS[fn](self_v, y)))
        if target in _METHOD_BINARY:
            if kw:
                raise Unsupported(f"{target} with keyword arguments")
            return _binary(_METHOD_BINARY[target], self_v, self_t, rest[0], tan(a[1]), batch)
        if target == "neg":
            return -self_v, (None if self_t is None else -self_t)
        if target == "size":
            return self_v.size(*rest), None
        if target == "to":
            y = self_v.to(*rest, **kw)
            if self_t is not None and (y.device != self_t.device or not y.is_floating_point()):
                raise Unsupported("to() that moves a tangent off its device or to a non-float type")
            return y, (None if self_t is None else self_t.to(y.dtype))
        if target in _SHAPE_METHODS:
            y = getattr(self_v, target)(*rest, **kw)
            return y, _reshape_tangent(self_v, y, self_t)
        if target == "__getitem__":
            return self_v[rest[0]], _index_tangent(self_t, rest[0])
        raise Unsupported(str(target))

    @staticmethod
    def _function(n, val, tan, batch):
        a, target = n.args, n.target
        if target in _BINARY:
            if target is operator.neg:
                return _binary(target, val(a[0]), tan(a[0]), None, None, batch)
            return _binary(target, val(a[0]), tan(a[0]), val(a[1]), tan(a[1]), batch)
        if target in _ACT_FUNCS:
            x, tx = val(a[0]), tan(a[0])
            kw = {k: val(v) for k, v in n.kwargs.items()}
            extra = tuple(val(v) for v in a[1:])
            y = target(x, *extra, **kw)
            return y, (None if tx is None else _scale(tx, _ACT_FUNCS[target](x, y, *extra, **kw)))
        if target in (torch.cat, torch.concat):
            parts = a[0]
            dim = a[1] if len(a) > 1 else n.kwargs.get("dim", 0)
            vs = [val(p) for p in parts]
            ts = [tan(p) for p in parts]
            y = torch.cat(vs, dim)
            return y, (_cat_tangent(vs, ts, dim, y) if any(t is not None for t in ts) else None)
        if target is F.linear:
            x, tx = val(a[0]), tan(a[0])
            w = val(a[1])
            b = val(a[2]) if len(a) > 2 else val(n.kwargs.get("bias"))
            if tan(a[1]) is not None or (len(a) > 2 and tan(a[2]) is not None):
                raise Unsupported("linear with a variable weight")
            return F.linear(x, w, b), _linear_tangent(tx, w)
        if target is getattr:
            return getattr(val(a[0]), a[1]), None
        if getattr(target, "jlaw_value_check", False):
            return target(*(val(v) for v in a), **{k: val(v) for k, v in n.kwargs.items()}), None
        if target is operator.getitem:
            x, tx = val(a[0]), tan(a[0])
            idx = val(a[1])
            if not isinstance(x, torch.Tensor):  # e.g. x.shape[1]
                return x[idx], None
            return x[idx], _index_tangent(tx, idx)
        if target is torch.flatten:
            x, tx = val(a[0]), tan(a[0])
            y = torch.flatten(x, *(val(v) for v in a[1:]), **{k: val(v) for k, v in n.kwargs.items()})
            return y, _reshape_tangent(x, y, tx)
        raise Unsupported(str(target))


def _layer_norm(m: nn.LayerNorm, x: torch.Tensor, tx):
    """LayerNorm over the last axis: with x^ = (x - mean) * r, r = 1 / sqrt(var + eps), the tangent is
    weight * r * (t - mean(t) - x^ * mean(x^ t)) (means over the last axis)."""
    y = F.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps)
    if tx is None:
        return y, None
    if x.ndim != 2:
        raise Unsupported("LayerNorm of a value that is not (B, H)")
    tx = _mat(tx)
    mean = x.mean(-1, keepdim=True)
    r = torch.rsqrt(x.var(-1, unbiased=False, keepdim=True) + m.eps)
    xh = _cast(((x - mean) * r).unsqueeze(1), tx)  # (B, 1, H)
    tc = tx - tx.mean(-1, keepdim=True)
    t = (tc - xh * (xh * tc).mean(-1, keepdim=True)) * _cast(r.unsqueeze(1), tx)
    if m.weight is not None:
        t = t * _cast(m.weight, tx)
    return y, t


def _linear_tangent(tx, weight: torch.Tensor):
    if tx is None:
        return None
    if isinstance(tx, _Scaled):
        if tx.d.shape[0] >= weight.shape[0]:  # Q (K, out, H) is no larger than the (B, K, H) it replaces
            return tx.linear(weight)
        tx = tx.materialize()
    return torch.matmul(tx, _cast(weight, tx).mT)


def _same(out, ref) -> bool:
    return (
        isinstance(out, torch.Tensor)
        and isinstance(ref, torch.Tensor)
        and out.shape == ref.shape
        and out.dtype == ref.dtype
        and torch.equal(out, ref)
    )


# ---------------------------------------------------------------------------
# The cache and the two entry points the batched evaluation calls

#: a network with this attribute set to a torch dtype (``torch.float32``) gets its traced tangents in that dtype
#: while its values stay in the network's own: the Jacobian GEMMs of a float64 network at float32 speed (about
#: 2x on one core), for a relative Jacobian error of ~1e-6, which moves LM's steps, not its residuals or its
#: stopping test. Unset (the default) keeps the tangents in the network's dtype.
TANGENT_DTYPE_ATTR = "jlaw_tangent_dtype"

#: network -> (input signature, tracer or None when unsupported)
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: counters, for tests and the benchmark's profile: traces built, guard re-traces, fallbacks
STATS = {"traced": 0, "retraced": 0, "unsupported": 0}


def _signature(args: tuple) -> tuple:
    return tuple((a.ndim, a.dtype, a.device) for a in args)


def _tracer(network, args: tuple, rebuild: bool = False) -> TangentTracer | None:
    if not isinstance(network, nn.Module):
        return None
    sig = _signature(args)
    entry = _CACHE.get(network)
    if entry is not None and entry[0] == sig and not rebuild:
        return entry[1]
    tracer = TangentTracer.build(network, args)
    STATS["traced" if tracer is not None else "unsupported"] += 1
    _CACHE[network] = (sig, tracer)
    return tracer


def forward_jacobian(
    network, args: tuple, wrt: int, tangent: torch.Tensor, reference: torch.Tensor
) -> torch.Tensor | None:
    """Derivative of ``network(*args)`` w.r.t. ``args[wrt]`` along the K directions of ``tangent``.

    ``tangent`` is (Bt, K, *args[wrt].shape[1:]) with Bt = 1 (the same directions for every sample) or B;
    ``reference`` is the network's own output for ``args`` (the guard compares the traced value with it).
    Returns (B, *out.shape[1:], K)-ordered columns as a (B, D, K) view, or None when the network is not
    supported (the caller uses its exact path).
    """
    low = getattr(network, TANGENT_DTYPE_ATTR, None)
    if isinstance(low, torch.dtype) and tangent.is_floating_point() and low.itemsize < tangent.dtype.itemsize:
        tangent = tangent.to(low)
    tracer = _tracer(network, args)
    for attempt in range(2):
        if tracer is None:
            return None
        try:
            out, t = tracer.run(args, wrt, tangent)
        except Unsupported:
            _CACHE[network] = (_signature(args), None)
            STATS["unsupported"] += 1
            return None
        if _same(out, reference):
            break
        if attempt:  # still different after a fresh trace: never trust the trace for this network
            _CACHE[network] = (_signature(args), None)
            STATS["unsupported"] += 1
            return None
        STATS["retraced"] += 1  # a Python attribute the trace froze has changed (or a submodule was replaced)
        tracer = _tracer(network, args, rebuild=True)
    batch = reference.shape[0]
    if t is None:  # the output does not depend on this argument
        t = torch.zeros((1, tangent.shape[1], *reference.shape[1:]), dtype=reference.dtype, device=reference.device)
    if t.ndim != 3:
        return None
    return t.expand(batch, *t.shape[1:]).transpose(1, 2)  # (B, K, D) -> (B, D, K)


def fast_tangents(network: nn.Module, dtype: torch.dtype = torch.float32) -> nn.Module:
    """Mark ``network`` for tangents in ``dtype`` (`TANGENT_DTYPE_ATTR`); returns it."""
    setattr(network, TANGENT_DTYPE_ATTR, dtype)
    return network


def forget(network) -> None:
    """Drop the cached trace of ``network`` (the guard does this by itself when the forward changes)."""
    _CACHE.pop(network, None)


__all__ = ["TangentTracer", "Unsupported", "forward_jacobian", "forget", "fast_tangents", "STATS", "TANGENT_DTYPE_ATTR"]
