"""Independent windows of a recording solved serially, on local processes and (optionally) on Ray."""

import time

import bench_args
import numpy as np

from jlaw_gtsam.bench.suite import Row
from jlaw_gtsam.bench.windows import solve_window, window_specs
from jlaw_gtsam.core.parallel import available_cores, map_windows

if __name__ == "__main__":
    p = bench_args.parser(__doc__)
    p.add_argument("--windows", type=int, default=8)
    p.add_argument("--T", type=int, default=256)
    p.add_argument("--D", type=int, default=64)
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    p.add_argument("--ray", metavar="ADDRESS", default=None, help="also run on Ray ('local' starts one)")
    args = p.parse_args()
    bench_args.setup(args)
    specs = window_specs(args.windows, args.T, args.D)
    case = f"{args.windows} windows, latent T={args.T} D={args.D}"
    runs = {
        "serial (workers=1)": dict(workers=1),
        f"processes (workers={args.workers or min(available_cores(), args.windows)})": dict(workers=args.workers),
    }
    if args.ray:
        runs[f"ray ({args.ray})"] = dict(ray_address=args.ray)
    rows, ref = [], None
    for name, kw in runs.items():
        t0 = time.perf_counter()
        out = map_windows(solve_window, specs, **kw)
        sec = time.perf_counter() - t0
        if ref is None:
            ref, ref_s = out, sec
        same = all(np.array_equal(a["z"], b["z"]) for a, b in zip(ref, out))
        note = "" if kw.get("workers") == 1 else "includes worker start-up"
        rows.append(
            Row(
                "scale-out",
                case,
                name,
                f"{sec:.2f} s",
                "1",
                "identical to serial" if same else "DIFFERS",
                f"serial/this {ref_s / sec:.2f}×",
                note,
            )
        )
    bench_args.print_rows(rows)
