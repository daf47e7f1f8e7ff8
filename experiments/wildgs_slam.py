"""WildGS-style slam (issue 5): `python experiments/wildgs_slam.py [--quick] [-o DIR]` (see docs/wildgs.md)."""

import sys

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "wildgs-slam", *sys.argv[1:]]))
