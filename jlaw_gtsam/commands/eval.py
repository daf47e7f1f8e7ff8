"""`jlaw eval SEQ TRAJ.txt...`: ATE and RPE of TUM trajectories against a sequence's ground truth (evo's way)."""

from __future__ import annotations

import sys
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="ATE / RPE of TUM trajectories against a sequence's ground truth",
        description="Associates each trajectory with the ground truth by timestamp (closest first, each stamp "
        "once, within --max-diff seconds; evo's default 0.01), then prints per trajectory: ATE = RMSE "
        "(and mean, max) of the translation error after the rigid Umeyama alignment of the positions "
        "(evo_ape tum GT EST -a; --scale adds scale, as -as; --no-align compares raw poses), and RPE "
        "over --delta frames: RMSE of the translation (m) and rotation angle (deg) of "
        "(Q_i^-1 Q_i+d)^-1 (P_i^-1 P_i+d) (evo_rpe tum GT EST --delta d --delta_unit f).",
    )
    p.add_argument("sequence", metavar="SEQ", help="a sequence directory (its groundtruth.txt) or a groundtruth file")
    p.add_argument(
        "trajectories", nargs="*", metavar="TRAJ.txt", help="TUM trajectories (timestamp tx ty tz qx qy qz qw)"
    )
    p.add_argument("--odometry", action="store_true", help="also evaluate the sequence's integrated odometry.txt")
    p.add_argument("--max-diff", type=float, default=0.01, help="association tolerance in seconds (default 0.01)")
    p.add_argument("--delta", type=int, default=1, help="RPE frame delta (default 1)")
    p.add_argument("--scale", action="store_true", help="Sim(3) alignment (with scale) for the ATE")
    p.add_argument("--no-align", action="store_true", help="ATE without alignment")
    p.add_argument("--json", metavar="OUT.json", help="also write the numbers as JSON")
    p.set_defaults(handler=run)


def run(args) -> int:
    import numpy as np

    from jlaw_gtsam.data.tum import associate, read_trajectory
    from jlaw_gtsam.eval.metrics import umeyama_alignment
    from jlaw_gtsam.eval.rpe import relative_errors

    if not args.trajectories and not args.odometry:
        raise JlawError("give at least one trajectory (or --odometry)")
    if not args.max_diff > 0:
        raise JlawError(f"--max-diff must be positive, got {args.max_diff}")
    if args.delta < 1:
        raise JlawError(f"--delta must be at least 1, got {args.delta}")
    if args.scale and args.no_align:
        raise JlawError("--scale and --no-align exclude each other")
    seq = Path(args.sequence)
    gt_file = seq / "groundtruth.txt" if seq.is_dir() else seq
    if (
        args.json is not None
    ):  # before any work: never an input (the ground truth, a trajectory, a file of the sequence)
        from jlaw_gtsam.core.io import check_outputs

        check_outputs(
            {"--json": args.json},
            input_files=[gt_file, *args.trajectories],
            input_dirs=[seq] if seq.is_dir() else [],
        )
    gt_t, gt_p = read_trajectory(gt_file)
    rows = []
    estimates = [(str(t), *read_trajectory(t)) for t in args.trajectories]
    if args.odometry:
        estimates.append(("odometry", *_odometry(seq, args.max_diff)))
    for name, t, P in estimates:
        pairs = associate(t, gt_t, args.max_diff)
        if len(pairs) < 3:
            raise JlawError(f"{name}: only {len(pairs)} poses match the ground truth within {args.max_diff} s (need 3)")
        i, j = np.array(pairs).T
        E, R = P[i], gt_p[j]
        pe, pr = E[:, :3, 3], R[:, :3, 3]
        if not args.no_align:
            rot, tr, s = umeyama_alignment(pe, pr, with_scale=args.scale)
            pe = (s * (rot @ pe.T)).T + tr
        err = np.linalg.norm(pe - pr, axis=1)
        row = {
            "trajectory": name,
            "matched": len(pairs),
            "poses": len(t),
            "ate_rmse": float(np.sqrt(np.mean(err**2))),
            "ate_mean": float(err.mean()),
            "ate_max": float(err.max()),
        }
        if len(pairs) <= args.delta:
            raise JlawError(
                f"{name}: --delta {args.delta} needs more than {args.delta} matched poses, found {len(pairs)}"
            )
        te, re = relative_errors(E, R, args.delta)
        row["rpe_trans_rmse"] = float(np.sqrt(np.mean(te**2)))
        row["rpe_rot_rmse_deg"] = float(np.sqrt(np.mean(re**2)))
        rows.append(row)
    width = max(10, *(len(r["trajectory"]) for r in rows))
    align = "none" if args.no_align else ("Sim(3)" if args.scale else "SE(3)")
    print(f"ground truth: {gt_file} ({len(gt_t)} poses); ATE alignment {align}; RPE delta {args.delta} frame(s)")
    print(
        f"{'trajectory':<{width}} {'matched':>7} {'ATE rmse m':>10} {'ATE mean':>9} {'ATE max':>8} "
        f"{'RPE m':>9} {'RPE deg':>8}"
    )
    for r in rows:
        print(
            f"{r['trajectory']:<{width}} {r['matched']:>7} {r['ate_rmse']:>10.4f} {r['ate_mean']:>9.4f} "
            f"{r['ate_max']:>8.4f} {r.get('rpe_trans_rmse', float('nan')):>9.5f} "
            f"{r.get('rpe_rot_rmse_deg', float('nan')):>8.4f}"
        )
    if args.json:
        from jlaw_gtsam.core.io import write_json_atomic

        out = Path(args.json)
        write_json_atomic(
            out,
            {
                "groundtruth": str(gt_file),
                "alignment": align,
                "delta": args.delta,
                "max_diff": args.max_diff,
                "rows": rows,
            },
        )
        print(f"wrote {out}", file=sys.stderr)
    return 0


def _odometry(seq: Path, max_diff: float) -> tuple:
    """The sequence's odometry integrated from the ground-truth pose of its first frame (alignment removes the
    choice of start anyway)."""
    import numpy as np

    from jlaw_gtsam.core.lie import dead_reckon
    from jlaw_gtsam.data.sequence import load_sequence

    if not seq.is_dir():
        raise JlawError("--odometry needs SEQ to be a sequence directory")
    s = load_sequence(seq, max_difference=max(max_diff, 0.02))
    first = s.groundtruth[0] if s.gt_mask is not None and s.gt_mask[0] else np.eye(4)
    return s.timestamps, dead_reckon(first, s.odometry)


__all__ = ["register", "run"]
