"""The whole benchmark suite: the same as `jlaw bench` (pass --quick, --json FILE, --markdown FILE, ...)."""

import sys

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
