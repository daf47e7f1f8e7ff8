"""Which learned factors are evaluated together: grouping by what a network computes, not by its Python object.

Batching (one torch call per group of factors) is what makes learned factors
cheap, and it used to be keyed by the network object: a user who wraps the
same network in a new module (or lambda) per factor got one torch call per
factor, silently (T=64: 1.2 s instead of 63 ms per solve, measured). Here the
key of a network is a *fingerprint*: the same object, or objects of the same
type whose parameters and buffers are the same tensors, whose submodules have
equal fingerprints, and whose other attributes are equal simple values (or the
same objects); functions and lambdas by their code and what their closures
hold. Two networks with equal fingerprints compute the same function, so the
group is evaluated with its first record's network. Anything the fingerprint
cannot see through (hooks, unusual callables) keeps its own group, and when
many factors of one type end up in groups of one, `group_records` warns once
with the fix.
"""

from __future__ import annotations

import functools
import inspect
import types
import warnings
from collections import defaultdict
from collections.abc import Callable, Hashable, Sequence
from typing import Any

import torch

#: a record type with at least this many groups, averaging under 2 records each, gets the warning
WARN_MIN_GROUPS = 8
_warned: set[type] = set()
_MODULE_STATE: frozenset[str] | None = None


def _module_state() -> frozenset[str]:
    global _MODULE_STATE
    if _MODULE_STATE is None:
        _MODULE_STATE = frozenset(vars(torch.nn.Module()))
    return _MODULE_STATE


def _hooked(m: torch.nn.Module) -> bool:
    return any(
        getattr(m, name, None)
        for name in (
            "_forward_hooks",
            "_forward_pre_hooks",
            "_backward_hooks",
            "_backward_pre_hooks",
            "_forward_hooks_with_kwargs",
            "_forward_pre_hooks_with_kwargs",
        )
    )


def _value_fp(v: Any, depth: int) -> Hashable:
    if v is None or isinstance(v, bool | int | str | bytes):
        return (type(v), v)
    if isinstance(v, float | complex):
        return (type(v), v) if v == v else ("id", id(v))  # NaN != NaN: never merge on it
    if isinstance(v, torch.dtype | torch.device):
        return (type(v), str(v))
    if depth > 0 and isinstance(v, tuple):
        return ("tuple", tuple(_value_fp(x, depth - 1) for x in v))
    if depth > 0 and isinstance(v, torch.nn.Module):
        return _module_fp(v, depth - 1)
    if depth > 0 and isinstance(v, types.FunctionType | functools.partial):
        return _callable_fp(v, depth - 1)
    return ("id", id(v))  # tensors held as plain attributes, lists, dicts, other objects: only the same object


def _module_fp(m: torch.nn.Module, depth: int) -> Hashable:
    if _hooked(m) or depth <= 0:
        return ("id", id(m))
    state = _module_state()
    attrs = tuple(sorted((k, _value_fp(v, depth)) for k, v in vars(m).items() if k not in state))
    params = tuple((k, id(p)) for k, p in m._parameters.items())
    buffers = tuple((k, id(b)) for k, b in m._buffers.items())
    children = tuple((k, None if c is None else _module_fp(c, depth - 1)) for k, c in m._modules.items())
    return ("module", type(m), m.training, params, buffers, children, attrs)


def _callable_fp(f, depth: int) -> Hashable:
    if isinstance(f, functools.partial):
        kw = tuple(sorted((k, _value_fp(v, depth)) for k, v in f.keywords.items()))
        return ("partial", _value_fp(f.func, depth), tuple(_value_fp(a, depth) for a in f.args), kw)
    cells = tuple(_value_fp(c.cell_contents, depth) for c in (f.__closure__ or ()))
    defaults = tuple(_value_fp(d, depth) for d in (f.__defaults__ or ()))
    kwdefaults = tuple(sorted((k, _value_fp(v, depth)) for k, v in (f.__kwdefaults__ or {}).items()))
    return ("function", f.__code__, id(f.__globals__), cells, defaults, kwdefaults)


def network_key(network: Any) -> Hashable:
    """A hashable key, equal for networks that compute the same function (see the module docstring)."""
    try:
        if isinstance(network, torch.nn.Module):
            return _module_fp(network, 8)
        if isinstance(network, types.FunctionType | functools.partial):
            return _callable_fp(network, 8)
    except (ValueError, TypeError):  # an empty closure cell, an unhashable corner: only the same object
        pass
    return ("id", id(network))


def memo_network_key() -> Callable[[Any], Hashable]:
    """`network_key` memoized by object for one grouping pass (records of one network share the work)."""
    memo: dict[int, tuple[Any, Hashable]] = {}

    def key(network: Any) -> Hashable:
        hit = memo.get(id(network))
        if hit is None:
            hit = memo[id(network)] = (network, network_key(network))  # the object kept: its id stays unique
        return hit[1]

    return key


@functools.cache
def _takes_network_key(cls: type) -> bool:
    """Whether ``cls.group_key`` accepts the ``network_key`` argument (record types written before it did not)."""
    try:
        return len(inspect.signature(cls.group_key).parameters) >= 2
    except (TypeError, ValueError):  # pragma: no cover - a builtin or an odd descriptor
        return False


def group_records(records: Sequence, extra: Callable[[Any], Hashable] | None = None) -> dict[Hashable, list]:
    """Records by ``(record.group_key(network_key), extra(record))``, insertion-ordered; warns once per record type
    when most of its factors could not be batched together."""
    key = memo_network_key()
    out: dict[Hashable, list] = defaultdict(list)
    for r in records:
        gk = r.group_key(key) if _takes_network_key(type(r)) else r.group_key()
        out[(gk, None if extra is None else extra(r))].append(r)
    _warn_if_unbatched(out)
    return dict(out)


def _warn_if_unbatched(groups: dict[Hashable, list]) -> None:
    by_type: dict[type, list[int]] = defaultdict(list)
    for members in groups.values():
        by_type[type(members[0])].append(len(members))
    for cls, sizes in by_type.items():
        if cls in _warned or len(sizes) < WARN_MIN_GROUPS or sum(sizes) >= 2 * len(sizes):
            continue
        _warned.add(cls)
        warnings.warn(
            f"{sum(sizes)} {cls.__name__} factors are evaluated in {len(sizes)} separate torch calls, because "
            "their networks are different objects that do not share parameters and state (e.g. a new module "
            "or lambda built per factor around differently captured objects). Pass the same network object to "
            "every factor to get one batched call per network.",
            RuntimeWarning,
            stacklevel=3,
        )


__all__ = ["network_key", "memo_network_key", "group_records", "WARN_MIN_GROUPS"]
