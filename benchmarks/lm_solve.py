"""One LM solve of a latent chain (or coupled pose-latent chain) by every method, as table rows."""

import bench_args

from jlaw_gtsam.bench.problems import ChainSpec
from jlaw_gtsam.bench.solve import bench_solve
from jlaw_gtsam.bench.suite import solve_rows

if __name__ == "__main__":
    p = bench_args.parser(__doc__)
    p.add_argument("--T", type=int, default=512)
    p.add_argument("--D", type=int, default=64)
    p.add_argument("--poses", action="store_true", help="coupled pose-latent chain")
    p.add_argument("--methods", default="a,a_gtsam,b,c,d,e", help="comma-separated: a,a_gtsam,b,c,d,e")
    p.add_argument(
        "--b-max-iterations",
        type=int,
        default=None,
        help="time only this many iterations of (b) and extrapolate (said so in the table)",
    )
    args = p.parse_args()
    bench_args.setup(args)
    case = bench_solve(
        ChainSpec(T=args.T, D=args.D, poses=args.poses),
        methods=tuple(args.methods.split(",")),
        repeats=args.repeats,
        b_max_iterations=args.b_max_iterations,
    )
    bench_args.print_rows(solve_rows(case))
