"""jl.optimize against Theseus 0.2.3 LM (CHOLMOD) on the same latent chain, warm, interleaved, same objective.

Needs the peers extra (see docs/benchmarks.md): apt-get install libsuitesparse-dev; pip install cython numpy;
pip install --no-build-isolation "scikit-sparse<0.5"; pip install -e ".[peers]".
"""

import bench_args

from jlaw_gtsam.bench import theseus
from jlaw_gtsam.bench.problems import ChainSpec
from jlaw_gtsam.bench.solve import bench_solve
from jlaw_gtsam.bench.suite import solve_rows

if __name__ == "__main__":
    p = bench_args.parser(__doc__)
    p.add_argument("--T", type=int, default=256)
    p.add_argument("--D", type=int, default=64)
    args = p.parse_args()
    bench_args.setup(args)
    if not theseus.available():
        raise SystemExit(theseus.INSTALL_HINT)
    case = bench_solve(ChainSpec(T=args.T, D=args.D), methods=("a", "c", "e"), repeats=args.repeats)
    bench_args.print_rows(solve_rows(case))
    a, e = case.rows["a"], case.rows["e"]
    print(
        f"\nTheseus / jl.optimize: {case.ratio('e', 'a'):.2f}x wall, {case.cpu_ratio('e', 'a'):.2f}x CPU; "
        f"objectives {a.final_error:.10g} vs {e.final_error:.10g} "
        f"({(e.final_error - a.final_error) / a.final_error:+.1e} rel.)"
    )
