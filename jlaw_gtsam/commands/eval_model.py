"""`jlaw eval-model REC.h5 [REC2.h5 ...]`: how good is a checkpoint's world model (one table)."""

from __future__ import annotations

import math
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "eval-model",
        help="score a checkpoint's world model on PushT recordings: prediction vs identity, probes, the block",
        description="Encodes every frame of each recording with the checkpoint's encoder and prints one table "
        "(a column per recording): one-step prediction error against the identity z_t+k = z_t, the error at "
        "the end of 1-, 4- and 16-step open-loop rollouts against holding the first latent, ridge-probe R^2 "
        "(fitted on the first half of the episodes, scored on the second) of agent xy, block xy (state "
        "columns 2-3), block angle (cos, sin) and block centre of gravity from the latents, the block decoded "
        "after k-step rollouts against holding it where it was (rollouts where it moved more than "
        "--moved-threshold units), and the R^2 of the checkpoint's proprio decoder h(s). Definitions: "
        "jlaw_gtsam.eval.world_model and docs/pusht.md ('World model'). The recordings need pixels, action "
        "and state columns (as `jlaw record pusht` writes) and at least 2 episodes.",
    )
    p.add_argument("recordings", nargs="+", metavar="REC.h5", help="PushT recordings (never seen in training)")
    p.add_argument(
        "--checkpoint", metavar="DIR", help="a jlaw checkpoint directory (default: the shipped PushT checkpoint)"
    )
    p.add_argument("--json", metavar="OUT.json", help="also write every metric as JSON (a list, one per recording)")
    p.add_argument(
        "--moved-threshold",
        type=float,
        default=10.0,
        help="a rollout counts for the block rows when the block moved more than this (units of the 512 arena; "
        "default 10)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    p.set_defaults(handler=run)


def run(args) -> int:
    if not math.isfinite(args.moved_threshold) or args.moved_threshold < 0:
        raise JlawError(f"--moved-threshold must be a finite number >= 0, got {args.moved_threshold}")
    if args.threads < 1:
        raise JlawError(f"--threads must be at least 1, got {args.threads}")
    for rec in args.recordings:
        if not Path(rec).is_file():
            raise JlawError(f"no recording {rec}")
    if args.checkpoint is not None and not Path(args.checkpoint).is_dir():
        raise JlawError(f"no checkpoint directory {args.checkpoint}")
    if args.json is not None:  # before any work: never a recording nor a file of the checkpoint
        from jlaw_gtsam.core.io import check_outputs
        from jlaw_gtsam.pipelines.pusht import resolve_checkpoint

        check_outputs(
            {"--json": args.json}, input_files=args.recordings, input_dirs=[resolve_checkpoint(args.checkpoint)]
        )
    from jlaw_gtsam.commands.common import logger
    from jlaw_gtsam.eval.world_model import format_table
    from jlaw_gtsam.pipelines.model_eval import evaluate_checkpoint

    results = evaluate_checkpoint(
        args.recordings,
        args.checkpoint,
        moved_threshold=args.moved_threshold,
        threads=args.threads,
        say=logger(args.quiet),
    )
    names = [Path(r).name for r in args.recordings]
    if len(set(names)) < len(names):
        names = [str(r) for r in args.recordings]
    print(f"checkpoint {results[0]['checkpoint']} (frameskip {results[0]['frameskip']})")
    print(format_table(results, names))
    if args.json:
        from jlaw_gtsam.core.io import write_json_atomic

        write_json_atomic(args.json, _plain(results))
    return 0


def _plain(results: list[dict]) -> list[dict]:
    """NaN -> None (strict JSON)."""
    return [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in results]
