"""One damped linear solve of a latent chain, every way: why GTSAM is slow on dense latent blocks."""

import bench_args

from jlaw_gtsam.bench.linsolve import study
from jlaw_gtsam.bench.suite import Row

if __name__ == "__main__":
    p = bench_args.parser(__doc__)
    p.add_argument("--T", type=int, default=512)
    p.add_argument("--D", type=int, default=192)
    args = p.parse_args()
    bench_args.setup(args)
    ways = study(args.T, args.D, repeats=args.repeats)
    ref = ways[0].seconds
    rows = [
        Row(
            "linear solve",
            w.case,
            w.way,
            f"{w.seconds:.3f} s",
            str(w.n),
            "" if w.max_rel_diff is None else f"max rel. diff {w.max_rel_diff:.1e}",
            "" if w.max_rel_diff is None else f"default/this {ref / w.seconds:.2f}×",
            w.note,
        )
        for w in ways
    ]
    bench_args.print_rows(rows)
