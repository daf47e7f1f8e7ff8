"""`jlaw docs`: regenerate (or check) the tables of docs/*.md from the committed results in docs/results."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "docs",
        help="regenerate the tables in docs/*.md from docs/results/*.json",
        description="Every table of docs/*.md between '<!-- table: KEY -->' and '<!-- /table -->' is rendered "
        "from docs/results/NAME.json (written by `jlaw experiment NAME -o docs/results`). With --check nothing "
        "is written and the exit status is 1 when a table differs from its JSON.",
    )
    p.add_argument("--check", action="store_true", help="only report tables that differ from their JSON")
    p.add_argument("--root", default=".", metavar="DIR", help="the repository root (default: the current directory)")
    p.set_defaults(handler=run)


def run(args) -> int:
    from jlaw_gtsam.core.errors import JlawError
    from jlaw_gtsam.experiments.doctables import update_docs

    root = Path(args.root)
    if not (root / "docs").is_dir():
        raise JlawError(f"{root}: no docs/ directory (give the repository root with --root)")
    changed = update_docs(root, check=args.check)
    for c in changed:
        print(("differs: " if args.check else "updated: ") + c, file=sys.stderr)
    if args.check and changed:
        return 1
    if not changed:
        print("every generated table matches its results file", file=sys.stderr)
    return 0
