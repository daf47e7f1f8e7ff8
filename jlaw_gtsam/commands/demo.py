"""`jlaw demo`: the PushT tables (I and III, quick) on the shipped sample and checkpoint; `--synthetic`: the
synthetic SE(3) coupled problem as a table (and a plot)."""

from __future__ import annotations

from pathlib import Path

from jlaw_gtsam.commands.common import add_settings_arguments, logger, settings_from
from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run J-LAW on the shipped PushT sample (Tables I and III, quick), or a synthetic problem",
        description="Default: the PushT pipeline on the shipped sample recording (6 episodes never used in "
        "training) and the shipped checkpoint: frozen-encoder targets, windows of 16 frames, latent "
        "factor graphs, and the quick versions of the paper's Table I (open-loop vs factor graph vs "
        "revisit loops) and Table III (masked: learned loops and landmarks; outage: proprio "
        "coupling), one worker process per core (--workers). --synthetic: fits a small predictor and pose "
        "decoder on random walks of a synthetic world (seconds), then solves a held-out SE(3) "
        "circuit with revisits by open-loop rollout, the latent-only factor graph, pose-only "
        "decoding and alternating J-LAW, and prints latent RMSE, endpoint error and pose RMSE. "
        "Needs no download.",
    )
    p.add_argument("--synthetic", action="store_true", help="run the synthetic SE(3) demo instead of PushT")
    p.add_argument("--max-windows", type=int, default=40, help="PushT: held-out test windows per table (default 40)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the test circuit and its noise, or of the PushT split and masks (default 0)",
    )
    p.add_argument("--steps", type=int, default=160, help="synthetic: length of the test trajectory (default 160)")
    p.add_argument("--latent-dim", type=int, default=8, help="synthetic: latent dimension D (default 8)")
    p.add_argument("--rounds", type=int, default=6, help="synthetic: alternating rounds K (default 6)")
    p.add_argument("--plot", metavar="FILE.png", help="synthetic: also draw trajectories and latent error over time")
    p.add_argument("--json", metavar="FILE.json", help="also write the table(s) as JSON")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    add_settings_arguments(p, workers_default="one per core")
    p.set_defaults(handler=run)


def check_output_file(out) -> None:
    """An output file the demo writes at the end: its directory exists and it is not a directory itself."""
    if not out:
        return
    if not Path(out).resolve().parent.is_dir():
        raise JlawError(f"output directory {Path(out).resolve().parent} does not exist")
    if Path(out).exists() and not Path(out).is_file():
        raise JlawError(f"{out} exists and is not a file")


def run(args) -> int:
    if not args.synthetic:
        return run_pusht(args)
    if args.steps < 40:
        raise JlawError(f"--steps must be at least 40 so the circuit has revisits, got {args.steps}")
    if args.latent_dim < 1 or args.rounds < 1:
        raise JlawError("--latent-dim and --rounds must be positive")
    for out in (args.json, args.plot):  # fail before the work, not after it
        check_output_file(out)
    from jlaw_gtsam.pipelines.synthetic import run_synthetic_demo

    say = logger(args.quiet)
    result = run_synthetic_demo(
        seed=args.seed, steps=args.steps, latent_dim=args.latent_dim, rounds=args.rounds, say=say
    )
    print(result.table())
    print(f"(dead-reckoned odometry alone: pose RMSE {result.config['odometry_pose_rmse']:.4f} m)")
    if args.json:
        from jlaw_gtsam.core.io import write_json_atomic

        write_json_atomic(
            args.json,
            {
                "rows": [
                    {
                        "setting": "synthetic",
                        "method": r.method,
                        "latent_rmse": r.latent_rmse,
                        "endpoint_error": r.endpoint_error,
                        "pose_rmse": None if r.poses is None else r.pose_rmse,
                        "seconds": r.seconds,
                    }
                    for r in result.rows
                ],
                "config": result.config,
            },
        )
        say(f"wrote {args.json}")
    if args.plot:
        from jlaw_gtsam.pipelines.plots import plot_demo

        plot_demo(result, args.plot)
        say(f"wrote {args.plot}")
    return 0


def run_pusht(args) -> int:
    if args.plot:
        raise JlawError("--plot is only drawn for the synthetic demo (add --synthetic)")
    if args.max_windows < 2:
        raise JlawError(f"--max-windows must be at least 2, got {args.max_windows}")
    check_output_file(args.json)
    import time

    import torch

    from jlaw_gtsam.experiments import pusht_table1, pusht_table3
    from jlaw_gtsam.pipelines.pusht import prepare

    torch.set_num_threads(1)
    settings = settings_from(args, workers=0)  # every core unless --workers / JLAW_WORKERS say otherwise
    say = logger(args.quiet)
    t0 = time.perf_counter()
    data = prepare(True, args.seed, say=say, max_test=args.max_windows, max_val=min(8, args.max_windows))
    r1 = pusht_table1.run(True, args.seed, say, settings=settings, data=data)
    print(pusht_table1.markdown(r1))
    r3 = pusht_table3.run(True, args.seed, say, settings=settings, data=data)
    print(pusht_table3.markdown(r3))
    say(f"PushT demo finished in {time.perf_counter() - t0:.0f} s")
    if args.json:
        from jlaw_gtsam.core.io import write_json_atomic

        write_json_atomic(
            args.json, {"rows": r1["rows"] + r3["rows"], "config": {"table1": r1["config"], "table3": r3["config"]}}
        )
        say(f"wrote {args.json}")
    return 0
