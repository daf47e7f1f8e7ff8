"""Per-step latency (median, p95 at T = 250, 500, 1000, 2000) and peak memory of the iSAM2 smoother."""

import bench_args

from jlaw_gtsam.bench.problems import ChainSpec
from jlaw_gtsam.bench.smoother import SmootherConfig, run_smoother
from jlaw_gtsam.bench.suite import smoother_rows

if __name__ == "__main__":
    p = bench_args.parser(__doc__)
    p.add_argument("--T", type=int, default=2000)
    p.add_argument("--D", type=int, default=64)
    p.add_argument("--lag", type=float, default=None, help="fixed-lag window in steps (default: full iSAM2)")
    p.add_argument("--threshold", type=float, default=0.1, help="iSAM2 relinearization threshold (default 0.1)")
    p.add_argument("--skip", type=int, default=1, help="iSAM2 relinearizeSkip")
    args = p.parse_args()
    bench_args.setup(args)
    cfg = SmootherConfig(lag=args.lag, relinearize_threshold=args.threshold, relinearize_skip=args.skip)
    run = run_smoother(ChainSpec(T=args.T, D=args.D), cfg, batch_reference=args.lag is None)
    bench_args.print_rows(smoother_rows(run, args.D))
