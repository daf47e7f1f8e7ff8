"""Shared argument handling for the benchmark scripts (not part of the library)."""

from __future__ import annotations

import argparse


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--repeats", type=int, default=3, help="runs per figure (median)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    return p


def setup(args) -> None:
    import torch

    torch.set_num_threads(args.threads)


def print_rows(rows) -> None:
    from jlaw_gtsam.bench.suite import SuiteResult, format_table

    print(format_table(SuiteResult(rows=rows)))
