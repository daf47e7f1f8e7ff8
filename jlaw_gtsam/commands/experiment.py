"""`jlaw experiment NAME`: run one of the paper's tables / figures and write JSON, markdown and plots."""

from __future__ import annotations

import inspect
from pathlib import Path

from jlaw_gtsam.commands.common import add_settings_arguments, logger, settings_from
from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    from jlaw_gtsam.experiments import EXPERIMENTS

    p = sub.add_parser(
        "experiment",
        help="run one of the paper's experiments (tables and figures)",
        description="Runs an experiment and writes OUT/NAME.json ({'rows': [...], 'config': ...}), "
        "OUT/NAME.md (the table) and, where the experiment has one, OUT/NAME.png.",
    )
    p.add_argument("name", metavar="NAME", help=f"one of: {', '.join(sorted(EXPERIMENTS))}")
    p.add_argument("--quick", action="store_true", help="a small version that finishes in a few minutes")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument(
        "-o",
        "--output",
        default="results",
        metavar="DIR",
        help="directory for the JSON, markdown and PNG files (default ./results, created if missing)",
    )
    p.add_argument(
        "--recording",
        metavar="REC.h5",
        help="pusht-table1 / pusht-table3: run on this recording (stable-worldmodel HDF5 layout with pixels, "
        "action, proprio and state); its episodes are split 40/20/40 %% into train / validation / test "
        "(1/3 each below 10 episodes) with --seed. Default: the evaluation recording made once under the cache",
    )
    p.add_argument(
        "--checkpoint",
        metavar="DIR",
        help="pusht-table1 / pusht-table3: a checkpoint written by `jlaw train pusht` (default: the shipped one); "
        "se3-posegraph: a `jlaw train tum` checkpoint of the room of --scenes (required)",
    )
    p.add_argument(
        "--max-test",
        type=int,
        metavar="N",
        help="pusht-table1 / pusht-table3: at most N test windows, spread evenly over the test episodes "
        "(default: 1000, or 40 with --quick)",
    )
    p.add_argument(
        "--max-val",
        type=int,
        metavar="N",
        help="pusht-table1 / pusht-table3: at most N validation windows for the selections (default: 60, or 8 "
        "with --quick)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip the PNG figure")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    add_settings_arguments(p, scenes=True, workers_default="one per core")
    p.set_defaults(handler=run)


def run(args) -> int:
    from jlaw_gtsam.core.io import atomic_path, write_json_atomic
    from jlaw_gtsam.experiments import load

    module = load(args.name)
    settings = settings_from(args, workers=0)  # every core unless --workers / JLAW_WORKERS say otherwise
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise JlawError(f"--output {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    say = logger(args.quiet)
    extra = {}
    params = inspect.signature(module.run).parameters
    for name in ("recording", "checkpoint", "max_test", "max_val"):
        value = getattr(args, name, None)
        if value is None:
            continue
        if name not in params:
            raise JlawError(f"experiment {args.name} takes no --{name.replace('_', '-')}")
        if name in ("max_test", "max_val") and value < 1:
            raise JlawError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
        if name == "recording" and not Path(value).is_file():
            raise JlawError(f"--recording {value}: no such file")
        if name == "checkpoint" and not Path(value).is_dir():
            raise JlawError(f"--checkpoint {value}: no such directory")
        extra[name] = value
    result = module.run(quick=args.quick, seed=args.seed, say=say, settings=settings, **extra)
    table = module.markdown(result)
    write_json_atomic(out / f"{args.name}.json", result)
    with atomic_path(out / f"{args.name}.md") as tmp:
        Path(tmp).write_text(table)
    print(table)
    if hasattr(module, "plot") and not args.no_plot:
        module.plot(result, str(out / f"{args.name}.png"))
    say(f"wrote {out}/{args.name}.json, .md" + ("" if args.no_plot or not hasattr(module, "plot") else ", .png"))
    return 0
