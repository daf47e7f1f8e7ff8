"""The paper's tables and figures, one module each, behind `jlaw experiment NAME`.

Each module defines ``TITLE``, ``run(quick: bool = False, seed: int = 0, say=None, *, settings=None) -> dict``
(``settings``: a `jlaw_gtsam.core.settings.Settings` with the cache and scene directories and workers) returning
``{"rows": [{"setting": ..., "method": ..., <metric>: value, ...}], "config": {...}}``, ``markdown(result)``,
and optionally ``plot(result, path)``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from jlaw_gtsam.core.errors import JlawError

EXPERIMENTS = {
    "robustness": "jlaw_gtsam.experiments.robustness",
    "posegraph-benchmarks": "jlaw_gtsam.experiments.posegraph_benchmarks",
    "pusht-table1": "jlaw_gtsam.experiments.pusht_table1",
    "pusht-table3": "jlaw_gtsam.experiments.pusht_table3",
    "wildgs-table2": "jlaw_gtsam.experiments.wildgs_table2",
    "wildgs-table4": "jlaw_gtsam.experiments.wildgs_table4",
    "wildgs-fig2": "jlaw_gtsam.experiments.wildgs_fig2",
    "wildgs-slam": "jlaw_gtsam.experiments.wildgs_slam",
    "se3-posegraph": "jlaw_gtsam.experiments.se3_posegraph",
}


def load(name: str) -> ModuleType:
    if name not in EXPERIMENTS:
        raise JlawError(f"unknown experiment {name!r}; choose from {', '.join(sorted(EXPERIMENTS))}")
    return importlib.import_module(EXPERIMENTS[name])


def markdown_table(rows: list[dict], columns: list[str], floatfmt: str = ".4f") -> str:
    """A GitHub markdown table of ``rows`` with the given columns (missing values as '-')."""

    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return format(v, floatfmt)
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
