"""Connected components of a graph given as pairs (union-find with path halving)."""

from __future__ import annotations

from collections.abc import Hashable, Iterable


class UnionFind:
    """Disjoint sets over hashable items, created on first use."""

    def __init__(self) -> None:
        self.parent: dict[Hashable, Hashable] = {}

    def find(self, a: Hashable) -> Hashable:
        parent = self.parent
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(self, a: Hashable, b: Hashable) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            # the smaller root survives, so a component is named by its smallest member (for sortable items)
            try:
                keep, drop = (ra, rb) if ra <= rb else (rb, ra)  # type: ignore[operator]
            except TypeError:
                keep, drop = rb, ra
            self.parent[drop] = keep

    def items(self) -> list[Hashable]:
        return list(self.parent)


def components_of_pairs(pairs: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
    """(item, component id) for every item of the pairs, sorted; ids number the components by their smallest item."""
    uf = UnionFind()
    for i, j in pairs:
        uf.union(int(i), int(j))
    roots = sorted({uf.find(t) for t in uf.items()})
    ids = {r: k for k, r in enumerate(roots)}
    return sorted((t, ids[uf.find(t)]) for t in uf.items())


__all__ = ["UnionFind", "components_of_pairs"]
