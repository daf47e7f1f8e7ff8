"""`jlaw demo`: the paper's methods on a synthetic coupled problem, as a table (and a plot)."""

from __future__ import annotations

import json
import sys

from jlaw_gtsam.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="run J-LAW and its baselines on a built-in synthetic problem",
        description="Fits a small predictor and pose decoder on random walks of a synthetic world (seconds), "
                    "then solves a held-out SE(3) circuit with revisits by open-loop rollout, the latent-only "
                    "factor graph, pose-only decoding and alternating J-LAW, and prints latent RMSE, endpoint "
                    "error and pose RMSE. Needs no download.")
    p.add_argument("--seed", type=int, default=0, help="seed of the test circuit and its noise (default 0)")
    p.add_argument("--steps", type=int, default=160, help="length of the test trajectory (default 160)")
    p.add_argument("--latent-dim", type=int, default=8, help="latent dimension D (default 8)")
    p.add_argument("--rounds", type=int, default=6, help="alternating rounds K (default 6)")
    p.add_argument("--plot", metavar="FILE.png", help="also draw trajectories and latent error over time")
    p.add_argument("--json", metavar="FILE.json", help="also write the table as JSON")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    p.set_defaults(handler=run)


def run(args) -> int:
    if args.steps < 40:
        raise JlawError(f"--steps must be at least 40 so the circuit has revisits, got {args.steps}")
    if args.latent_dim < 1 or args.rounds < 1:
        raise JlawError("--latent-dim and --rounds must be positive")
    from pathlib import Path
    for out in (args.json, args.plot):  # fail before the work, not after it
        if out and not Path(out).resolve().parent.is_dir():
            raise JlawError(f"output directory {Path(out).resolve().parent} does not exist")
    from jlaw_gtsam.pipeline import run_synthetic_demo

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    result = run_synthetic_demo(seed=args.seed, steps=args.steps, latent_dim=args.latent_dim, rounds=args.rounds,
                                say=say)
    print(result.table())
    print(f"(dead-reckoned odometry alone: pose RMSE {result.config['odometry_pose_rmse']:.4f} m)")
    if args.json:
        from jlaw_gtsam.io import write_json_atomic
        write_json_atomic(args.json, {
            "rows": [{"setting": "synthetic", "method": r.method, "latent_rmse": r.latent_rmse,
                      "endpoint_error": r.endpoint_error, "pose_rmse": None if r.poses is None else r.pose_rmse,
                      "seconds": r.seconds} for r in result.rows],
            "config": result.config})
        say(f"wrote {args.json}")
    if args.plot:
        from jlaw_gtsam.plots import plot_demo
        plot_demo(result, args.plot)
        say(f"wrote {args.plot}")
    return 0
