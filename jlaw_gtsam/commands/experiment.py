"""`jlaw experiment NAME`: run one of the paper's tables / figures and write JSON, markdown and plots."""

from __future__ import annotations

import sys
from pathlib import Path

from jlaw_gtsam.errors import JlawError


def register(sub) -> None:
    from jlaw_gtsam.experiments import EXPERIMENTS

    p = sub.add_parser("experiment", help="run one of the paper's experiments (tables and figures)",
                       description="Runs an experiment and writes OUT/NAME.json ({'rows': [...], 'config': ...}), "
                                   "OUT/NAME.md (the table) and, where the experiment has one, OUT/NAME.png.")
    p.add_argument("name", metavar="NAME", help=f"one of: {', '.join(sorted(EXPERIMENTS))}")
    p.add_argument("--quick", action="store_true", help="a small version that finishes in a few minutes")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("-o", "--output", default="results", metavar="DIR",
                   help="directory for the JSON, markdown and PNG files (default ./results, created if missing)")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG figure")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    p.set_defaults(handler=run)


def run(args) -> int:
    from jlaw_gtsam.experiments import load
    from jlaw_gtsam.io import write_json_atomic, atomic_path

    module = load(args.name)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise JlawError(f"--output {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    result = module.run(quick=args.quick, seed=args.seed, say=say)
    table = module.markdown(result)
    write_json_atomic(out / f"{args.name}.json", result)
    with atomic_path(out / f"{args.name}.md") as tmp:
        Path(tmp).write_text(table)
    print(table)
    if hasattr(module, "plot") and not args.no_plot:
        module.plot(result, str(out / f"{args.name}.png"))
    say(f"wrote {out}/{args.name}.json, .md" + ("" if args.no_plot or not hasattr(module, "plot") else ", .png"))
    return 0
