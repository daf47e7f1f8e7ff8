"""`jlaw smooth`: J-LAW smoothing of a PushT recording (windowed latent graphs) or of a TUM-layout SE(3)
sequence directory (one pose + latent graph over the whole trajectory: `commands.smooth_sequences`)."""

from __future__ import annotations

import sys

from jlaw_gtsam.commands import smooth_sequences
from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "smooth",
        help="smooth a recording (windowed latent graphs) or a sequence directory (poses + latents, whole trajectory)",
        description="Encodes every frame with the checkpoint's frozen encoder (pixels are resized to its input "
        "size), cuts each episode into windows of --window frames at the checkpoint's frameskip "
        "(one chain per phase, so every raw step is covered once), solves each window's latent graph "
        "(observations where the mask keeps them + transitions [+ state revisit loops, landmarks, "
        "proprio coupling]) and writes OUT.h5 with a 'latent' column (one row per step, ep_len / "
        "ep_offset layout, loadable by stable-worldmodel's load_dataset) and per-window metrics as "
        "window_* file attributes. The input is opened read-only; OUT.h5 appears only when complete "
        "(finished windows are kept in OUT.h5.partial/ for --resume; one run at a time per output). A "
        "sequence directory (rgb.txt, odometry.txt, ...) is smoothed as one graph over the whole trajectory "
        "(see the sequence options below and docs/sequences.md).",
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="recordings (RECORDING.h5) or sequence directories, never modified; several inputs need -o DIR",
    )
    p.add_argument(
        "-o", "--output", required=True, metavar="OUT.h5", help="output HDF5 file (a directory for several inputs)"
    )
    p.add_argument(
        "--checkpoint",
        metavar="DIR|FILE.pt",
        help="a jlaw checkpoint directory (default: the shipped PushT one; for a sequence: one made by 'jlaw "
        "train tum'), or a LeWM / stable-worldmodel checkpoint: a folder with config.json and weights.pt or a "
        "single *.pt (as LeWM's training saves weights_epoch_N.pt), or the .pt file itself",
    )
    p.add_argument(
        "--action-stats",
        metavar="auto|FILE.json|M1,M2:S1,S2",
        help="action z-scoring of the predictor: auto (per-dimension mean / std of the recording's actions, "
        "as LeWM's normaliser; the default for a LeWM, which keeps none), a JSON file with action_mean and "
        "action_std, or the values per raw action dimension (default for a jlaw checkpoint: its own)",
    )
    p.add_argument(
        "--convert-actions",
        action="store_true",
        help="convert the recording's actions exactly to the checkpoint's convention (absolute targets <-> "
        "stable-worldmodel's relative moves) with each row's agent xy from the state or proprio column",
    )
    p.add_argument("--episodes", metavar="LIST", help="comma-separated episode indices (default: all)")
    p.add_argument(
        "--window",
        type=_window,
        default=16,
        help="frames per window (default 16), or 'all': one graph per episode (and frameskip phase)",
    )
    p.add_argument(
        "--mask",
        default="none",
        help="hide visual observations: none (default), random:P (each step "
        "hidden with probability P) or outage:N (last N frames)",
    )
    p.add_argument("--mask-seed", type=int, default=0, help="seed of random masks (default 0)")
    p.add_argument(
        "--loops",
        choices=("none", "state", "learned"),
        default="none",
        help="latent loop factors: none (default), state-derived revisits (needs a state column) or learned "
        "(the checkpoint's loop-proposal model on the observed latents; no state used)",
    )
    p.add_argument(
        "--landmarks", action="store_true", help="landmark variables of a place map built from the recording's states"
    )
    p.add_argument("--coupling", action="store_true", help="proprio coupling factors z_t - h(s_t) at the hidden steps")
    p.add_argument("--couple-weight", type=float, default=3.0, help="coupling weight (default 3)")
    p.add_argument("--loop-weight", type=float, default=20.0, help="loop weight (default 20)")
    p.add_argument("--loop-cauchy", type=float, default=0.5, help="loop Cauchy scale (default 0.5)")
    p.add_argument("--obs-sigma", type=float, help="observation sigma (default 0.5 x the transition sigma)")
    p.add_argument(
        "--pred-sigma",
        type=float,
        help="transition sigma (default: RMS one-step residual on the recording's observed steps)",
    )
    p.add_argument(
        "--max-iterations",
        type=int,
        help="LM iterations per window (default 30); for a sequence, per LM solve (default 100)",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1; 0 = one per core)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the finished windows of OUT.h5.partial/ (refused when the checkpoint's content, the "
        "input, an option or the jlaw_gtsam version differs)",
    )
    p.add_argument("--force", action="store_true", help="replace OUT.h5 if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    smooth_sequences.add_sequence_arguments(p)
    p.set_defaults(handler=run)


def _window(text: str):
    if text == "all":
        return "all"
    import argparse

    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of frames or 'all', got {text!r}") from None


def _episodes(spec):
    if spec is None:
        return None
    try:
        eps = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise JlawError(f"--episodes must be comma-separated integers, got {spec!r}") from None
    if not eps or min(eps) < 0:
        raise JlawError(f"--episodes must list non-negative episode indices, got {spec!r}")
    return eps


def run(args) -> int:
    from jlaw_gtsam.pipelines.smooth import SmoothOptions, smooth_recording

    if args.workers < 0:
        raise JlawError(f"--workers must be >= 0, got {args.workers}")
    if args.action_stats is not None:  # refuse a malformed value before any model is loaded
        from jlaw_gtsam.data.actions import parse_action_stats

        parse_action_stats(args.action_stats)
    opts = SmoothOptions(
        window=args.window,
        mask=args.mask,
        mask_seed=args.mask_seed,
        loops=args.loops,
        landmarks=args.landmarks,
        coupling=args.coupling,
        couple_weight=args.couple_weight,
        obs_sigma=args.obs_sigma,
        pred_sigma=args.pred_sigma,
        loop_weight=args.loop_weight,
        loop_cauchy=args.loop_cauchy,
        max_iterations=30 if args.max_iterations is None else args.max_iterations,
    ).validate()
    if smooth_sequences.wants_dispatch(args):
        workers = None if args.workers == 0 else args.workers
        pusht = {
            "episodes": _episodes(args.episodes),
            "options": opts,
            "action_stats": args.action_stats,
            "convert_actions": args.convert_actions,
        }
        return smooth_sequences.run(args, pusht, workers)

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    def warn(msg):  # also with --quiet
        print(f"warning: {msg}", file=sys.stderr, flush=True)

    s = smooth_recording(
        args.inputs[0],
        args.output,
        checkpoint=args.checkpoint,
        episodes=_episodes(args.episodes),
        options=opts,
        workers=None if args.workers == 0 else args.workers,
        resume=args.resume,
        force=args.force,
        progress=not args.quiet,
        say=say,
        action_stats=args.action_stats,
        convert_actions=args.convert_actions,
        warn=warn,
    )
    if not args.quiet:
        hid = (
            ""
            if s["latent_rmse_hidden"] != s["latent_rmse_hidden"]
            else f", hidden steps {s['latent_rmse_hidden']:.4f}"
        )
        print(
            f"wrote {s['output']}: {s['episodes']} episode(s), {s['steps']} steps, {s['windows']} windows in "
            f"{s['seconds']:.1f} s; latent RMSE vs encoder targets: all steps {s['latent_rmse_all']:.4f}{hid}",
            file=sys.stderr,
        )
    return 0
