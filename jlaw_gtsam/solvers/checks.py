"""Problems a graph can have that GTSAM would only report as a bad solve, or not at all.

- a variable that no factor touches would silently keep its initial value;
- a group of variables tied together only by relative factors (between,
  loop, landmark) and to nothing absolute has a free offset (gauge): the
  damped LM step stays finite but the answer is arbitrary.
Both are found structurally, before any solve, and named in the message.
"""

from __future__ import annotations

import gtsam

from jlaw_gtsam.core.components import UnionFind
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.keys import key_name

_RELATIVE = (gtsam.BetweenFactorVector, gtsam.BetweenFactorPose3)


def _names(keys, limit=8):
    keys = sorted(keys)
    more = f" and {len(keys) - limit} more" if len(keys) > limit else ""
    return ", ".join(key_name(k) for k in keys[:limit]) + more


def unused_variables(graph_keys: set[int], values: gtsam.Values) -> list[int]:
    return [k for k in values.keys() if k not in graph_keys]


def free_components(graph: gtsam.NonlinearFactorGraph) -> list[set[int]]:
    """Connected groups of variables with no factor other than relative ones."""
    uf = UnionFind()
    anchored_keys: list[int] = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        keys = list(f.keys())
        for k in keys:
            uf.union(keys[0], k)
        if not isinstance(f, _RELATIVE):
            anchored_keys.append(keys[0])
    anchored = {uf.find(k) for k in anchored_keys}
    groups: dict[int, set[int]] = {}
    for k in uf.items():
        root = uf.find(k)
        if root not in anchored:
            groups.setdefault(root, set()).add(k)
    return list(groups.values())


def check_constrained(graph: gtsam.NonlinearFactorGraph) -> None:
    free = free_components(graph)
    if free:
        keys = set().union(*free)
        raise JlawError(
            f"under-constrained graph: variables {_names(keys)} are tied only by relative factors "
            "(loops, landmarks, between) with nothing absolute (an observation, prior, transition "
            "or coupling); add a prior or a weak prior on them"
        )


def check_unused(graph_keys: set[int], values: gtsam.Values) -> None:
    unused = unused_variables(graph_keys, values)
    if unused:
        raise JlawError(
            f"variables {_names(unused)} have initial values but no factor constrains them "
            "(e.g. a masked latent with no observation, transition or coupling); remove them, add a "
            "weak prior, or pass allow_unused=True to keep them unchanged"
        )
