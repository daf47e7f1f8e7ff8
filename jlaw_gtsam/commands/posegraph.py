"""`jlaw posegraph`: classical pose-graph SLAM on a g2o / TORO file (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import os
import sys
import time

from jlaw_gtsam.core.errors import JlawError

DESCRIPTION = """\
Optimise a 2D or 3D pose graph stored as a g2o or TORO text file with GTSAM, as a
classical baseline next to the J-LAW graphs.

The file is validated line by line before GTSAM reads it. 2D or 3D is detected from
its records (VERTEX_SE2 / EDGE_SE2 / VERTEX2 / EDGE2, or VERTEX_SE3:QUAT /
EDGE_SE3:QUAT / VERTEX3 / EDGE3). A prior is put on the lowest-numbered pose, as GTSAM's
g2o examples do. Files without vertices (e.g. sphere2500.txt) are initialised by
composing the edges outwards from that pose.

By default the whole graph is solved at once with Levenberg-Marquardt; --isam2 adds the
poses one at a time, in key order, to GTSAM's iSAM2 and reports per-step latencies.
Progress goes to stderr, the summary to stdout.
"""

EPILOG = """\
examples:
  jlaw posegraph                              # sphere2500 shipped with gtsam, LM
  jlaw posegraph --isam2                      # same, incrementally
  jlaw posegraph my.g2o -o my_optimized.g2o   # write the optimised graph
"""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def register(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "posegraph",
        help="optimise a g2o / TORO pose graph with GTSAM (batch LM or incremental iSAM2)",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "input",
        metavar="IN",
        nargs="?",
        default=None,
        help="pose-graph file in g2o or TORO format, 2D or 3D "
        "(default: sphere2500.txt shipped with gtsam, 2500 poses, 4949 edges)",
    )
    parser.add_argument(
        "-o",
        "--output",
        metavar="OUT",
        default=None,
        help="write the optimised poses and the file's edges (without the added prior) to OUT as g2o, "
        "at full precision, atomically (temporary file + rename); by default nothing is written",
    )
    parser.add_argument(
        "--isam2",
        action="store_true",
        help="solve incrementally with iSAM2, adding one pose and its factors per step in key order, "
        "instead of batch Levenberg-Marquardt",
    )
    parser.add_argument(
        "--max-iterations",
        type=_positive_int,
        default=None,
        metavar="N",
        help="Levenberg-Marquardt only: stop after N iterations if not converged earlier (default: 100)",
    )
    parser.add_argument(
        "--relinearize-threshold",
        type=_nonnegative_float,
        default=None,
        metavar="T",
        help="iSAM2 only: relinearise a pose when its update exceeds T (default: 0.1, GTSAM's default)",
    )
    parser.add_argument(
        "--relinearize-skip",
        type=_positive_int,
        default=None,
        metavar="K",
        help="iSAM2 only: check for relinearisation every K steps (default: 10, GTSAM's default)",
    )
    parser.add_argument(
        "--final-updates",
        type=_nonnegative_int,
        default=None,
        metavar="N",
        help="iSAM2 only: after the last pose, run N extra updates relinearising every pose "
        "(default: 0, report the purely incremental result)",
    )
    parser.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress bar or per-iteration lines on stderr; the summary is still printed",
    )
    parser.set_defaults(handler=run)
    return parser


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.2f} ms"


def run(args: argparse.Namespace) -> int:
    from jlaw_gtsam.slam import g2o
    from jlaw_gtsam.slam import posegraph as pgm

    isam_only = {
        "--relinearize-threshold": args.relinearize_threshold,
        "--relinearize-skip": args.relinearize_skip,
        "--final-updates": args.final_updates,
    }
    if args.isam2 and args.max_iterations is not None:
        raise JlawError("--max-iterations applies to Levenberg-Marquardt only, not to --isam2")
    if not args.isam2:
        given = [name for name, value in isam_only.items() if value is not None]
        if given:
            raise JlawError(f"{', '.join(given)} applies to --isam2 only")
    if args.output is not None:
        out_dir = os.path.dirname(os.path.abspath(args.output))
        if not os.path.isdir(out_dir):  # fail before a long optimisation, not after it
            raise JlawError(f"{args.output}: directory {out_dir} does not exist")
        if os.path.isdir(args.output):
            raise JlawError(f"{args.output}: is a directory")

    path = args.input if args.input is not None else g2o.default_dataset()
    if args.output is not None:
        g2o.check_not_input(path, args.output)  # before loading, and never after the optimisation
    t_load = time.perf_counter()
    pg = g2o.load_pose_graph(path)
    t_load = time.perf_counter() - t_load

    out = sys.stdout
    print(f"input:          {pg.path}", file=out)
    source = "from the file's vertices" if pg.initial_source == "vertices" else "composed along the edges"
    print(
        f"poses:          {pg.num_poses} ({'3D, Pose3' if pg.is3d else '2D, Pose2'}; initial estimate {source})",
        file=out,
    )
    print(f"factors:        {pg.num_factors} ({pg.num_edges} edges + prior on pose {pg.first_key})", file=out)
    print(f"load time:      {t_load:.2f} s", file=out)
    out.flush()

    if args.isam2:
        threshold = 0.1 if args.relinearize_threshold is None else args.relinearize_threshold
        skip = 10 if args.relinearize_skip is None else args.relinearize_skip
        final_updates = 0 if args.final_updates is None else args.final_updates
        print(f"method:         iSAM2 (relinearize threshold {threshold:g}, skip {skip}), one pose per step", file=out)
        out.flush()
        bar = None
        if not args.quiet:
            from jlaw_gtsam.core.progress import progress_bar

            bar = progress_bar(total=pg.num_poses, unit="pose", desc="iSAM2", file=sys.stderr)

        def progress(done: int, total: int) -> None:
            if bar is not None:
                bar.update(done - bar.n)

        try:
            values, result = pgm.solve_isam2(
                pg,
                progress=progress,
                relinearize_threshold=threshold,
                relinearize_skip=skip,
                final_updates=final_updates,
            )
        finally:
            if bar is not None:
                bar.close()
    else:
        max_iterations = 100 if args.max_iterations is None else args.max_iterations
        print(f"method:         Levenberg-Marquardt (GTSAM defaults, at most {max_iterations} iterations)", file=out)
        out.flush()

        def progress(iteration: int, error: float) -> None:
            if not args.quiet:
                print(f"  LM iteration {iteration:3d}: error {error:.6g}", file=sys.stderr, flush=True)

        values, result = pgm.solve_batch(pg, max_iterations=max_iterations, progress=progress)

    print(f"initial error:  {result.initial_error:.9g}", file=out)
    print(f"final error:    {result.final_error:.9g}", file=out)
    if result.method == "lm":
        state = "converged" if result.converged else "not converged, iteration limit reached"
        print(f"iterations:     {result.iterations} ({state})", file=out)
    else:
        extra = result.iterations - len(result.step_seconds)
        print(
            f"steps:          {len(result.step_seconds)} updates" + (f" + {extra} final updates" if extra else ""),
            file=out,
        )
    print(f"solve time:     {result.seconds:.2f} s", file=out)
    if result.step_seconds:
        s = result.latency_summary()
        print(f"step latency:   median {_ms(s['median'])}, p95 {_ms(s['p95'])}, max {_ms(s['max'])}", file=out)

    if args.output is not None:
        written = g2o.write_pose_graph(pg, values, args.output)
        print(f"output:         {written}", file=out)
    else:
        print("output:         not written (use -o OUT)", file=out)
    return 0
