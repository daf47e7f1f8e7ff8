"""Batch LM vs iSAM2 on GTSAM's bundled pose graphs: `python experiments/posegraph_benchmarks.py [--quick]`."""

import sys

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "posegraph-benchmarks", *sys.argv[1:]]))
