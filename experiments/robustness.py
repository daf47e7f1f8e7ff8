"""False-loop robustness sweep (issue 6): `python experiments/robustness.py [--quick] [-o DIR]`."""

import sys

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "robustness", *sys.argv[1:]]))
