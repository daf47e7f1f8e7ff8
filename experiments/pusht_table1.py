"""PushT Table 1 (issue 4): `python experiments/pusht_table1.py [--quick] [-o DIR]`."""

import sys

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", "pusht-table1", *sys.argv[1:]]))
