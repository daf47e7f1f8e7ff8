"""`jlaw record pusht`: record PushT episodes with real physics and a scripted policy into an HDF5 file."""

from __future__ import annotations

import sys
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "record",
        help="record episodes of an environment into an HDF5 recording",
        description="Record episodes into the stable-worldmodel HDF5 layout (flat columns pixels, action, "
        "proprio, state, episode_idx, step_idx plus ep_len / ep_offset), readable by "
        "jlaw_gtsam.data.recording.Recording and by stable-worldmodel.",
    )
    envs = p.add_subparsers(dest="env", metavar="ENV")
    envs.required = True
    q = envs.add_parser(
        "pusht",
        help="PushT (gym-pusht, real pymunk physics) driven by a scripted pushing policy",
        description="Runs gym_pusht/PushT-v0 (10 Hz, PD-controlled agent, absolute target actions in "
        "[0, 512]^2) under a scripted policy that pushes the T block, orbits it, pushes it back and "
        "orbits again, so that the agent and the block return near earlier states (revisits). "
        "Each row holds the observation before an action and that action. Deterministic for a "
        "given --seed. State: agent xy, block xy, block angle, agent velocity; proprio: agent xy "
        "and velocity.",
    )
    q.add_argument("-o", "--output", required=True, metavar="OUT.h5", help="the HDF5 file to write (atomically)")
    q.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    q.add_argument("--steps", type=int, default=300, help="steps per episode, at least 2 (default 300)")
    q.add_argument(
        "--seed", type=int, default=0, help="seed of initial states and policy noise, 0 to 2**32 - 1 (default 0)"
    )
    q.add_argument(
        "--policy",
        metavar="MIX",
        help="a mixture of policy families, e.g. contact:0.45,wander:0.25,scripted:0.30 (families: "
        "contact, strike, lunge, wander, scripted, goal, jab, spline; jlaw_gtsam.data.policies): each episode "
        "draws its family by weight; its length, reset seed and policy seed come from --seed. Default: "
        "the scripted pusher of the description with --steps steps per episode",
    )
    q.add_argument(
        "--lengths",
        metavar="LO:HI",
        help="with --policy: episode lengths drawn uniformly from LO..HI steps (default --steps for all)",
    )
    q.add_argument(
        "--heldout-layout",
        action="store_true",
        help="with --policy: 10 episodes of 150-220 steps and 40 of 90-130 (the layout of issue 9's held-out "
        "recordings; --episodes and --lengths are ignored)",
    )
    q.add_argument(
        "--shard",
        metavar="I/N",
        default="0/1",
        help="with --policy: record every N-th planned episode from the I-th, so N processes can record one "
        "plan into N files (default 0/1)",
    )
    q.add_argument("--image-size", type=int, default=96, help="side of the square RGB frames in pixels (default 96)")
    q.add_argument("--state-only", action="store_true", help="record no pixels (several times faster)")
    q.add_argument(
        "--relative-actions",
        action="store_true",
        help="store actions as stable-worldmodel's PushT does, (target - agent xy) / 100, instead of absolute "
        "targets (file attribute action_convention says which)",
    )
    q.add_argument(
        "--compression",
        choices=("gzip", "lzf", "blosc", "none"),
        default="gzip",
        help="HDF5 compression of the columns (default gzip: about 0.6 MB per 1000 steps of 96x96 "
        "frames, lzf about 2.3 MB, blosc (LZ4 through hdf5plugin, as the official PushT dataset is "
        "stored; readers need `import hdf5plugin`, which stable-worldmodel does) about 0.7 MB, none "
        "about 28 MB; stable-worldmodel 0.1.1 itself writes uncompressed, one row per chunk). Every "
        "choice is readable by stable-worldmodel's load_dataset",
    )
    q.add_argument("--force", action="store_true", help="replace OUT.h5 if it exists")
    q.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    q.set_defaults(handler=run_pusht)


def run_pusht(args) -> int:
    out = Path(args.output)
    if args.episodes < 1:
        raise JlawError(f"--episodes must be at least 1, got {args.episodes}")
    if args.steps < 2:
        raise JlawError(f"--steps must be at least 2, got {args.steps}")
    if not 0 <= args.seed < 2**32:
        raise JlawError(f"--seed must be between 0 and 2**32 - 1, got {args.seed}")
    if not 8 <= args.image_size <= 1024:
        raise JlawError(f"--image-size must be between 8 and 1024, got {args.image_size}")
    lengths, shard = _lengths(args.lengths), _shard(args.shard)
    if args.policy is None and (lengths is not None or args.heldout_layout or shard != (0, 1)):
        raise JlawError("--lengths, --heldout-layout and --shard need --policy")
    if args.policy is not None:
        from jlaw_gtsam.data.policies import parse_mixture

        parse_mixture(args.policy)  # a bad mixture fails before any recording
    if out.suffix not in (".h5", ".hdf5"):
        raise JlawError(f"-o {out}: the output must end in .h5 or .hdf5")
    if not out.resolve().parent.is_dir():
        raise JlawError(f"output directory {out.resolve().parent} does not exist")
    if out.exists() and not args.force:
        raise JlawError(f"{out} exists; pass --force to replace it")
    if out.exists() and not out.is_file():
        raise JlawError(f"{out} exists and is not a file")

    from jlaw_gtsam.data.pusht import record_pusht
    from jlaw_gtsam.data.recording import Recording
    from jlaw_gtsam.data.revisits import find_state_revisits

    obs_type = "state" if args.state_only else "pixels_agent_pos"
    info = record_pusht(
        out,
        episodes=args.episodes,
        steps=args.steps,
        seed=args.seed,
        image_size=args.image_size,
        obs_type=obs_type,
        compression=None if args.compression == "none" else args.compression,
        progress=not args.quiet,
        relative_actions=args.relative_actions,
        policy=args.policy,
        lengths=lengths,
        heldout_layout=args.heldout_layout,
        shard=shard,
    )
    if not args.quiet:
        with Recording.open(out, require=("action", "proprio", "state")) as rec:
            revisits = find_state_revisits(rec)
        per = revisits.within_episode().per_episode(info.episodes)
        shape = (
            f"{info.episodes} episodes x {info.steps} steps"
            if info.lengths is None
            else f"{info.episodes} episodes of {min(info.lengths)}-{max(info.lengths)} steps"
        )
        print(
            f"wrote {out}: {shape} ({info.total_steps} steps) in "
            f"{info.seconds:.1f} s, {info.steps_per_second:.0f} steps/s, {info.file_bytes / 1e6:.2f} MB "
            f"({info.bytes_per_1000_steps / 1e6:.2f} MB per 1000 steps)",
            file=sys.stderr,
        )
        print(
            f"revisits (block within 20, angle within pi/9, agent within 20, gap >= 20 steps): "
            f"{len(revisits.within_episode())} within episodes (min {per.min()}, mean {per.mean():.1f}, "
            f"max {per.max()} per episode), {len(revisits.across_episodes())} across episodes",
            file=sys.stderr,
        )
    return 0


def _lengths(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    lo, sep, hi = text.partition(":")
    try:
        pair = (int(lo), int(hi if sep else lo))
    except ValueError:
        raise JlawError(f"--lengths must be LO:HI (two integers), got {text!r}") from None
    if pair[0] < 2 or pair[1] < pair[0]:
        raise JlawError(f"--lengths must be LO:HI with 2 <= LO <= HI, got {text!r}")
    return pair


def _shard(text: str) -> tuple[int, int]:
    i, sep, n = text.partition("/")
    try:
        pair = (int(i), int(n))
    except ValueError:
        raise JlawError(f"--shard must be I/N (two integers), got {text!r}") from None
    if not sep or pair[1] < 1 or not 0 <= pair[0] < pair[1]:
        raise JlawError(f"--shard must be I/N with 0 <= I < N, got {text!r}")
    return pair
