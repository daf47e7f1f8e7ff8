"""Measurement code behind ``jlaw bench`` and ``benchmarks/``: problems, timings, the suite. Nothing here prints."""

from jlaw_gtsam.bench.problems import ChainSpec, Problem, make_problem
from jlaw_gtsam.bench.suite import SuitePlan, SuiteResult, format_table, run_suite

__all__ = ["ChainSpec", "Problem", "make_problem", "SuitePlan", "SuiteResult", "format_table", "run_suite"]
