"""The whole benchmark suite: the same as `jlaw bench` (pass --quick, --json FILE, --markdown FILE, ...)."""

import sys

import _common  # noqa: F401  (puts the repository on sys.path)

from jlaw_gtsam.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
