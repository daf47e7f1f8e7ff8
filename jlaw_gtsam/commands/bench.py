"""`jlaw bench`: learned factors against GTSAM's own optimizers, L-BFGS and iSAM2, as one table."""

from __future__ import annotations

import sys

from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="time J-LAW's LM against GTSAM, L-BFGS and iSAM2 on latent chains (one table)",
        description="Latent chains with Cauchy observation priors and MLP transition factors (and coupled "
        "pose-latent chains): one LM solve by jlaw_gtsam.optimize, by GTSAM's optimizer over the "
        "same CustomFactors, by GTSAM over native factors of the same sparsity, by torch L-BFGS; "
        "iSAM2 per-step latency; the dense-block linear solve; parallel windows. Every figure is a "
        "median over repeats, every ratio measured in this process. --quick takes under 2 minutes.",
    )
    p.add_argument("--quick", action="store_true", help="small sizes only (under 2 minutes)")
    p.add_argument("--repeats", type=int, default=3, help="runs per figure, interleaved across methods (default 3)")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1: on a shared 2-core machine more threads only contend)",
    )
    p.add_argument("--json", metavar="FILE.json", help="also write rows, targets and raw timings as JSON")
    p.add_argument("--markdown", metavar="FILE.md", help="also write the table and machine line as markdown")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    p.set_defaults(handler=run)


def run(args) -> int:
    if args.repeats < 1:
        raise JlawError(f"--repeats must be at least 1, got {args.repeats}")
    if args.threads < 1:
        raise JlawError(f"--threads must be at least 1, got {args.threads}")
    from pathlib import Path

    for out in (args.json, args.markdown):
        if out and not Path(out).resolve().parent.is_dir():
            raise JlawError(f"output directory {Path(out).resolve().parent} does not exist")
    import torch

    from jlaw_gtsam.bench.suite import SuitePlan, format_table, run_suite

    torch.set_num_threads(args.threads)

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    command = (
        "jlaw bench"
        + (" --quick" if args.quick else "")
        + (f" --repeats {args.repeats}" if args.repeats != 3 else "")
        + (f" --threads {args.threads}" if args.threads != 1 else "")
    )
    plan = SuitePlan.quick(args.repeats) if args.quick else SuitePlan.full(args.repeats)
    result = run_suite(plan, say=say, command=command)
    table = format_table(result)
    print(table)
    m = result.machine
    machine = (
        f"{m['cpu']}, {m['cores']} cores (shared), {m['platform']}; Python {m['python']}, torch {m['torch']} "
        f"({m['torch_threads']} thread), gtsam {m['gtsam']}, numpy {m['numpy']}; load average "
        f"{_load(m.get('load_average_start'))} at start, {_load(m.get('load_average_end'))} at end; "
        f"{result.seconds:.0f} s; `{command}`, {m['date']}"
    )
    print(f"\n{machine}")
    if args.json:
        from jlaw_gtsam.core.io import write_json_atomic

        write_json_atomic(args.json, result.to_json())
        say(f"wrote {args.json}")
    if args.markdown:
        from jlaw_gtsam.core.io import atomic_path

        with atomic_path(args.markdown) as tmp:
            Path(tmp).write_text(table + "\n\n" + machine + "\n")
        say(f"wrote {args.markdown}")
    return 0


def _load(load) -> str:
    return "?" if not load else "/".join(f"{x:.1f}" for x in load)
