"""WildGS-style table2 (issue 5): `python experiments/wildgs_table2.py [--quick] [-o DIR]` (see docs/wildgs.md)."""

import sys

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "wildgs-table2", *sys.argv[1:]]))
