"""CPU time of a phase-1b step of the PushT world-model recipe in float32 and in bfloat16 autocast."""

import bench_args

from jlaw_gtsam.bench.phase1b import Phase1bSpec, run_phase1b_precision

if __name__ == "__main__":
    p = bench_args.parser(__doc__)
    p.add_argument("--steps", type=int, default=40, help="phase-1b steps a run (default 40)")
    p.add_argument("--batch", type=int, default=128, help="segments a step (default 128, the recipe's)")
    p.add_argument("--rollout", type=int, default=20, help="raw steps a rollout (default 20, the recipe's)")
    p.add_argument("--hidden", type=int, default=256, help="raw-step predictor width (default 256, the recipe's)")
    args = p.parse_args()
    bench_args.setup(args)
    spec = Phase1bSpec(steps=args.steps, batch=args.batch, rollout=args.rollout, hidden=args.hidden)
    bench_args.print_rows(run_phase1b_precision(spec, repeats=args.repeats))
