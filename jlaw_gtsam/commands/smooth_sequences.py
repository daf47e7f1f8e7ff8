"""`jlaw smooth` for TUM-layout sequence directories and for many inputs at once (used by `commands.smooth`).

One input: a sequence directory is smoothed by `jlaw_gtsam.pipelines.sequence` into ``-o OUT.h5`` (and
``--trajectory OUT.txt``). Several inputs: ``-o`` is a directory that receives ``NAME.h5`` (and, for
sequences, ``NAME.txt``) per input; sequences run through `jlaw_gtsam.core.parallel.map_windows` (``--workers``
processes, or ``--ray ADDRESS``), recordings one after another with their windows spread the same way.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from jlaw_gtsam.core.errors import JlawError

if TYPE_CHECKING:
    from jlaw_gtsam.pipelines.sequence import SequenceOptions

#: --camera of 'jlaw smooth' and 'jlaw train tum' (parsed by jlaw_gtsam.data.camera)
CAMERA_HELP = (
    "camera intrinsics when the sequence has no scene.json / intrinsics.txt: fr1, fr2, fr3 (TUM's published "
    "calibrations), FILE (one line fx fy cx cy [depth_scale]) or fx,fy,cx,cy[,depth_scale]; default: detected from "
    "a directory named rgbd_dataset_freiburgN_*. Needed when the odometry is computed from depth.txt (no "
    "odometry.txt), see docs/sequences.md"
)


def add_sequence_arguments(p) -> None:
    g = p.add_argument_group("sequence directories (TUM layout; see 'jlaw train tum')")
    g.add_argument(
        "--trajectory",
        metavar="OUT.txt",
        help="also write the smoothed poses as a TUM trajectory (timestamp tx ty tz qx qy qz qw, one line per "
        "frame of rgb.txt; with several inputs NAME.txt is always written beside NAME.h5)",
    )
    g.add_argument(
        "--solver",
        default="alternating",
        help="alternating (J-LAW block coordinate descent with IRLS, default), joint (LM over poses and "
        "latents), pose-only (pose factors, then z = h(x)) or pose-graph (odometry + verified pose loops only: "
        "the classical baseline)",
    )
    g.add_argument("--camera", metavar="SPEC", help=CAMERA_HELP)
    g.add_argument("--rounds", type=int, default=6, help="alternating rounds (default 6)")
    g.add_argument("--no-irls", action="store_true", help="alternating without IRLS reweighting of the coupling")
    g.add_argument(
        "--online",
        action="store_true",
        help="feed the frames one at a time to iSAM2; writes online_* datasets (the estimate of each frame when "
        "it arrived) and per-step latencies; the final trajectory is the joint optimum (batch LM from iSAM2's "
        "last estimate)",
    )
    g.add_argument("--lag", type=int, metavar="N", help="with --online: a fixed-lag smoother over the last N frames")
    g.add_argument(
        "--relinearize-threshold",
        type=float,
        metavar="X",
        default=0.1,
        help="with --online: iSAM2 relinearizes a variable whose update exceeds this (default 0.1)",
    )
    g.add_argument(
        "--relinearize-skip",
        type=int,
        metavar="N",
        default=1,
        help="with --online: iSAM2 checks for relinearization every N steps (default 1)",
    )
    g.add_argument(
        "--anchor",
        default="auto",
        help="the prior on the first pose: auto (the first ground-truth pose when groundtruth.txt has one, the "
        "frame h(x) was trained in; else the identity), groundtruth, identity",
    )
    g.add_argument("--no-pose-loops", action="store_true", help="no verified pose loops (Φ_loop^X)")
    g.add_argument(
        "--loop-proposals",
        default="both",
        metavar="SOURCE",
        help="whose loop proposals depth verification sees: both (default: the checkpoint's place model and "
        "geometric ones from the dead-reckoned poses, within a radius growing with the path length), place, "
        "geometric",
    )
    g.add_argument("--no-latent-loops", action="store_true", help="no latent loops z_i = z_j (Φ_loop)")
    g.add_argument("--no-landmarks", action="store_true", help="no latent landmarks (Φ_lmk)")
    g.add_argument("--no-marginals", action="store_true", help="skip pose_sigma / latent_sigma")
    g.add_argument(
        "--couple-sigma",
        type=float,
        metavar="SIGMA",
        help="one coupling sigma for every dimension (default: the checkpoint's calibrated per-dimension "
        "sigmas, h(x)'s held-out error inflated by its autocorrelation time; older checkpoints: its held-out RMS)",
    )
    g.add_argument(
        "--couple-scale",
        type=float,
        metavar="S",
        help="weigh the calibrated coupling's information by S (sigmas / sqrt(S); 0: no coupling; default: the "
        "scale `jlaw train tum` chose by smoothing its held-out sequence)",
    )
    g.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="spread inputs (sequences) or windows (recordings) over Ray: auto, ray://host:port, or local",
    )


def is_sequence(path) -> bool:
    from jlaw_gtsam.data.sequence import is_sequence_dir

    return is_sequence_dir(path)


def wants_dispatch(args) -> bool:
    """Whether `commands.smooth` hands this call over: a sequence, several inputs, or Ray."""
    return len(args.inputs) > 1 or Path(args.inputs[0]).is_dir() or bool(args.ray)


def sequence_options(args) -> SequenceOptions:
    from jlaw_gtsam.pipelines.sequence import SequenceOptions

    return SequenceOptions(
        solver=args.solver,
        irls=not args.no_irls,
        rounds=args.rounds,
        online=args.online,
        lag=args.lag,
        latent_loops=not args.no_latent_loops,
        landmarks=not args.no_landmarks,
        pose_loops=not args.no_pose_loops,
        marginals=not args.no_marginals,
        anchor=args.anchor,
        couple_sigma=args.couple_sigma,
        couple_scale=args.couple_scale,
        relinearize_threshold=args.relinearize_threshold,
        relinearize_skip=args.relinearize_skip,
        max_iterations=100 if args.max_iterations is None else args.max_iterations,
        loop_proposals=args.loop_proposals,
    ).validate()


def _say(quiet: bool):
    def say(msg):
        if not quiet:
            print(msg, file=sys.stderr, flush=True)

    return say


def _check_inputs(inputs: list[Path]) -> str:
    kinds = set()
    for p in inputs:
        if is_sequence(p):
            kinds.add("sequence")
        elif p.is_dir():
            what = "is empty" if not any(p.iterdir()) else "has no rgb.txt"
            raise JlawError(
                f"{p} {what}: a sequence directory needs rgb.txt (timestamp path per frame) and odometry.txt "
                "(see docs/sequences.md)"
            )
        elif p.is_file():
            kinds.add("recording")
        else:
            raise JlawError(f"{p}: no such file or sequence directory")
    if len(kinds) > 1:
        raise JlawError("give either HDF5 recordings or sequence directories, not both in one call")
    names = [p.resolve().name if is_sequence(p) else p.stem for p in inputs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise JlawError(f"several inputs are named {dup[0]!r}: their outputs would collide in the output directory")
    return kinds.pop()


def run(args, pusht_options, workers) -> int:
    """Smooth ``args.inputs`` (see the module docstring); ``pusht_options`` are the recording options."""
    inputs = [Path(p) for p in args.inputs]
    kind = _check_inputs(inputs)
    made: list[Path] = []
    try:
        return _run(args, inputs, kind, pusht_options, workers, made)
    except BaseException:
        for d in made:  # a failure leaves no empty output directory behind
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        raise


def _run(args, inputs, kind, pusht_options, workers, made: list) -> int:
    say = _say(args.quiet)
    many = len(inputs) > 1
    out = Path(args.output)
    if many:
        if out.exists() and not out.is_dir():
            raise JlawError(f"-o {out}: with several inputs the output must be a directory")
        if not out.exists():
            if not out.resolve().parent.is_dir():
                raise JlawError(f"output directory {out.resolve().parent} does not exist")
            for p in inputs:
                r, rp = os.path.realpath(out), os.path.realpath(p)
                if r.startswith(rp.rstrip(os.sep) + os.sep):
                    raise JlawError(f"-o {out} lies inside the input {p}: outputs are never written into an input")
            try:
                out.mkdir()
            except OSError as exc:
                raise JlawError(f"cannot create {out}: {exc.strerror}") from None
            made.append(out)
        if args.trajectory:
            raise JlawError("--trajectory names one file: with several inputs NAME.txt is written in the -o directory")
    if kind == "recording":
        return _run_recordings(args, inputs, out, many, pusht_options, workers, say)
    if args.checkpoint is None:
        raise JlawError("smoothing a sequence needs --checkpoint CKPT (made by 'jlaw train tum')")
    opts = sequence_options(args)
    from dataclasses import asdict

    from jlaw_gtsam.pipelines.sequence import smooth_job, smooth_sequence

    if not many and not args.ray:
        s = smooth_sequence(
            inputs[0],
            out,
            checkpoint=args.checkpoint,
            trajectory=args.trajectory,
            options=opts,
            resume=args.resume,
            force=args.force,
            progress=not args.quiet,
            say=say,
            camera=args.camera,
        )
        _print_summary(s, args.quiet)
        return 0
    items = []
    for p in inputs:
        name = p.resolve().name
        h5 = out / f"{name}.h5" if many else out
        traj = (out / f"{name}.txt") if many else (Path(args.trajectory) if args.trajectory else None)
        items.append(
            {
                "input": str(p),
                "output": str(h5),
                "trajectory": None if traj is None else str(traj),
                "checkpoint": str(args.checkpoint),
                "options": asdict(opts),
                "resume": args.resume,
                "force": args.force,
                "camera": args.camera,
            }
        )
    from jlaw_gtsam.pipelines.sequence import check_outputs

    for it in items:  # fail before any work starts
        check_outputs(
            Path(it["output"]),
            None if it["trajectory"] is None else Path(it["trajectory"]),
            args.force,
            args.resume,
            inputs,
            Path(args.checkpoint),
        )
    from jlaw_gtsam.core.parallel import map_windows

    say(f"smoothing {len(items)} sequence(s)" + (f" on Ray at {args.ray}" if args.ray else ""))
    results = map_windows(smooth_job, items, workers=workers, ray_address=args.ray, progress=not args.quiet)
    for s in results:
        _print_summary(s, args.quiet)
    return 0


def _run_recordings(args, inputs, out, many, pusht_options, workers, say) -> int:
    from jlaw_gtsam.pipelines.smooth import smooth_recording

    for p in inputs:
        target = out / f"{p.stem}.h5" if many else out
        if many and target.exists() and args.resume and not target.with_name(target.name + ".partial").exists():
            say(f"{target}: already complete, kept (--resume)")
            continue
        s = smooth_recording(
            p,
            target,
            checkpoint=args.checkpoint,
            episodes=pusht_options["episodes"],
            options=pusht_options["options"],
            workers=workers,
            resume=args.resume,
            force=args.force,
            progress=not args.quiet,
            say=say,
            action_stats=pusht_options["action_stats"],
            convert_actions=pusht_options["convert_actions"],
            warn=lambda msg: print(f"warning: {msg}", file=sys.stderr, flush=True),
            ray_address=args.ray,
        )
        if not args.quiet:
            print(
                f"wrote {s['output']}: {s['episodes']} episode(s), {s['steps']} steps, {s['windows']} windows in "
                f"{s['seconds']:.1f} s; latent RMSE vs encoder targets: all steps {s['latent_rmse_all']:.4f}",
                file=sys.stderr,
            )
    return 0


def _print_summary(s: dict, quiet: bool) -> None:
    if quiet:
        return
    line = (
        f"wrote {s['output']}"
        + (f" and {s['trajectory']}" if s.get("trajectory") else "")
        + f": {s['frames']} frames, {s['solver']}, {s['pose_loops']} pose loops of {s['proposals']} proposals, "
        f"{s['landmarks']} landmarks, {s['seconds']:.1f} s"
    )
    m = s.get("metrics") or {}
    if m.get("loops"):
        e = m["loops"]
        line += f"; loop error vs ground truth median {1000 * e['median']:.1f} mm, max {1000 * e['max']:.1f} mm"
    if m.get("smoothed"):
        line += f"; ATE {m['smoothed']['ate']:.4f} m (odometry {m['odometry']['ate']:.4f} m"
        if m.get("online"):
            line += f", online per-frame {m['online']['ate']:.4f} m"
        line += ")"
    solve = s.get("solve", {})
    if "step_seconds_median" in solve:
        line += (
            f"; online step median {1000 * solve['step_seconds_median']:.0f} ms, "
            f"p95 {1000 * solve['step_seconds_p95']:.0f} ms"
        )
    print(line, file=sys.stderr)


__all__ = ["add_sequence_arguments", "wants_dispatch", "run", "sequence_options", "is_sequence"]
