"""`Graph`: a ``gtsam.NonlinearFactorGraph`` that owns the records of its learned factors and term labels.

It *is* a ``NonlinearFactorGraph`` (GTSAM's optimizers, ``ISAM2`` and
``graph.error`` take it as one), and beside every factor added through
``add`` it keeps the factor's learned record (or None) and the MAP term it
belongs to, so the batch linearizer reads them instead of looking factors
up, and the Python objects of its learned factors stay alive with the graph.
Plain ``gtsam.NonlinearFactorGraph``s work everywhere too (their learned
factors are found through `jlaw_gtsam.factors.base.record_of`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import gtsam

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.factors.base import LearnedRecord, record_of
from jlaw_gtsam.factors.terms import TERMS, term_of


class Graph(gtsam.NonlinearFactorGraph):
    """A factor graph with a record and a term label per factor: ``graph.add(factor, term="obs")``."""

    def __init__(self, factors: Iterable | gtsam.NonlinearFactorGraph | None = None):
        super().__init__()
        self._factors: list = []  # the Python objects, kept alive with the graph
        self._records: list[LearnedRecord | None] = []
        self._terms: list[str] = []
        if factors is not None:
            self.extend(factors)

    def add(self, factor, term: str | None = None) -> None:  # type: ignore[override]
        if not isinstance(factor, gtsam.NonlinearFactor):
            raise JlawError(f"Graph.add takes a gtsam.NonlinearFactor, got {type(factor).__name__}")
        if term is not None and term not in TERMS:
            raise JlawError(f"unknown term {term!r}; one of {', '.join(TERMS)}")
        record = record_of(factor)
        super().add(factor)
        self._factors.append(factor)
        self._records.append(record)
        self._terms.append(term if term is not None else term_of(factor, record))

    def extend(self, factors: Iterable | gtsam.NonlinearFactorGraph, terms: Iterable[str] | None = None) -> None:
        """Add every factor of an iterable or of another graph (a `Graph` keeps its labels)."""
        if isinstance(factors, Graph) and terms is None:
            terms = list(factors.terms)
        items = list(_factors_of(factors))
        labels = list(terms) if terms is not None else [None] * len(items)
        if len(labels) != len(items):
            raise JlawError(f"{len(labels)} term labels for {len(items)} factors")
        for f, t in zip(items, labels):
            self.add(f, t)

    push_back = extend  # GTSAM's name for adding a graph

    def record(self, i: int) -> LearnedRecord | None:
        """The learned record of factor ``i`` (None for a native factor)."""
        return self._records[i]

    def term(self, i: int) -> str:
        return self._terms[i]

    @property
    def terms(self) -> list[str]:
        return list(self._terms)

    @property
    def records(self) -> list[LearnedRecord]:
        """The records of every learned factor, in graph order."""
        return [r for r in self._records if r is not None]

    def __iter__(self) -> Iterator:
        return iter(_factors_of(self))


def _factors_of(graph) -> list:
    if isinstance(graph, gtsam.NonlinearFactorGraph):
        return [f for f in (graph.at(i) for i in range(graph.size())) if f is not None]
    return list(graph)


def factors_of(graph) -> list:
    """The factors of a graph (removed slots skipped) or an iterable of factors."""
    return _factors_of(graph)


def records_and_terms(
    graph: gtsam.NonlinearFactorGraph, terms: list[str] | None = None
) -> Iterator[tuple[int, gtsam.NonlinearFactor, LearnedRecord | None, str]]:
    """(index, factor, record or None, term) for every factor of any graph (a `Graph` reads its own table)."""
    if terms is not None and len(terms) != graph.size():
        raise JlawError(f"terms has {len(terms)} labels for a graph of {graph.size()} factors")
    own = isinstance(graph, Graph) and len(graph._records) == graph.size()
    for i in range(graph.size()):
        factor = graph.at(i)
        if factor is None:  # a removed slot
            continue
        record = graph.record(i) if own else record_of(factor)
        if terms is not None:
            term = terms[i]
        elif own:
            term = graph.term(i)
        else:
            term = term_of(factor, record)
        yield i, factor, record, term


__all__ = ["Graph", "factors_of", "records_and_terms"]
