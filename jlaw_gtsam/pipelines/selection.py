"""Hyper-parameter selection on validation data over grids that grow until the choice is inside them.

A value chosen at the edge of its grid says only "at least this much": the optimum may lie beyond. `select`
evaluates every combination of a grid, and while the best one sits at the edge of an axis it adds the next
value on that side (the axis' own geometric step) and evaluates the new combinations, up to
``max_extensions`` per side. Scores within ``tolerance`` (relative) of the best are ties, and of those the
one nearest the centre of the starting grid (geometric mean per axis, distances on a log scale) is chosen:
on a plateau (e.g. every observation sigma below some value fits validation equally well) the choice stays
at the plateau's inner end instead of running to the end of the grid. What it returns says which axes
still ended at an edge, so a table can report it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from jlaw_gtsam.core.errors import JlawError


@dataclass
class Axis:
    """One hyper-parameter: its starting values (sorted), and the factor between neighbours when the grid grows
    (``step``; None = fixed, e.g. a Gaussian / Cauchy switch). ``low`` / ``high`` bound the growth."""

    name: str
    values: Sequence
    step: float | None = None
    low: float = 0.0
    high: float = math.inf

    def __post_init__(self):
        self.values = list(self.values)
        if not self.values:
            raise JlawError(f"axis {self.name!r} has no values")
        if self.step is not None and not self.step > 1:
            raise JlawError(f"axis {self.name!r}: step must be > 1, got {self.step}")


@dataclass
class Selection:
    best: dict
    score: float
    table: list[dict] = field(default_factory=list)  # every combination evaluated: params + "score"
    at_edge: list[str] = field(default_factory=list)  # "name:low" / "name:high" where the best still sits
    grid: dict = field(default_factory=dict)  # the final values of every axis

    def as_dict(self) -> dict:
        return {
            "best": self.best,
            "score": self.score,
            "at_edge": self.at_edge,
            "grid": self.grid,
            "table": self.table,
        }


def select(
    axes: Sequence[Axis],
    score: Callable[[list[dict]], list[float]],
    *,
    minimize: bool = True,
    max_extensions: int = 4,
    tolerance: float = 1e-3,
    say: Callable[[str], None] | None = None,
) -> Selection:
    """The combination of best ``score`` (lower is better unless ``minimize=False``).

    ``score(list of param dicts) -> list of floats`` is called with the combinations not yet evaluated (so it
    can solve them in parallel). Scores within ``tolerance * |best|`` of the best are ties; of them, the one
    nearest the centre of the starting grid (log scale for positive numeric axes) is chosen, then the first
    in grid order.
    """
    grid = {a.name: list(a.values) for a in axes}
    centre = {a.name: _centre(a.values) for a in axes}
    done: dict[tuple, float] = {}
    grown = {(a.name, side): 0 for a in axes for side in ("low", "high")}
    sign = 1.0 if minimize else -1.0

    def combos():
        names = list(grid)
        return [dict(zip(names, vals)) for vals in itertools.product(*(grid[n] for n in names))]

    def key(params):
        return tuple(params[a.name] for a in axes)

    while True:
        todo = [c for c in combos() if key(c) not in done]
        if todo:
            for c, s in zip(todo, score(todo)):
                done[key(c)] = float(s)
        ordered = combos()
        best = _choose(ordered, [done[key(c)] for c in ordered], sign, tolerance, centre)
        changed = False
        for a in axes:
            vals = grid[a.name]
            if a.step is None:
                continue
            v = best[a.name]
            for side, edge, nxt in (("low", vals[0], vals[0] / a.step), ("high", vals[-1], vals[-1] * a.step)):
                if v != edge or grown[a.name, side] >= max_extensions:
                    continue
                if not a.low < nxt < a.high:
                    continue
                grid[a.name] = [nxt] + vals if side == "low" else vals + [nxt]
                grown[a.name, side] += 1
                changed = True
                if say:
                    say(f"  selection: {a.name}={v:g} at the {side} edge of its grid, adding {nxt:g}")
                break
        if not changed:
            break
    best = _choose(combos(), [done[key(c)] for c in combos()], sign, tolerance, centre)
    at_edge = []
    for a in axes:
        vals = grid[a.name]
        if len(vals) > 1 and best[a.name] == vals[0]:
            at_edge.append(f"{a.name}:low")
        if len(vals) > 1 and best[a.name] == vals[-1]:
            at_edge.append(f"{a.name}:high")
    table = [{**c, "score": done[key(c)]} for c in combos()]
    return Selection(dict(best), done[key(best)], table, at_edge, {k: list(v) for k, v in grid.items()})


def _centre(values) -> float | None:
    try:
        v = [float(x) for x in values]
    except (TypeError, ValueError):
        return None
    if all(x > 0 for x in v):
        return float(np.exp(np.mean(np.log(v))))
    return None


def _distance(c: dict, centre: dict) -> float:
    d = 0.0
    for name, m in centre.items():
        if m is not None:
            d += abs(math.log(float(c[name]) / m))
    return d


def _choose(ordered: list[dict], scores: list[float], sign: float, tolerance: float, centre: dict) -> dict:
    vals = [sign * s if math.isfinite(s) else math.inf for s in scores]
    best = min(vals)
    if not math.isfinite(best):
        return ordered[0]
    slack = abs(best) * tolerance
    tied = [(i, c) for i, (c, v) in enumerate(zip(ordered, vals)) if v <= best + slack]
    return min(tied, key=lambda ic: (_distance(ic[1], centre), ic[0]))[1]


__all__ = ["Axis", "Selection", "select"]
