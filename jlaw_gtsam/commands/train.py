"""`jlaw train pusht|tum`: Phase 1 (JEPA encoder + predictor) and Phase 2 (decoder) on a PushT recording or on
TUM-layout SE(3) sequences (plus their place model)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError


def register(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train a world model (and measurement decoder) on a recording",
        description="Train the J-LAW networks on a recording and write a checkpoint directory.",
    )
    envs = p.add_subparsers(dest="env", metavar="ENV")
    envs.required = True
    q = envs.add_parser(
        "pusht",
        help="PushT: JEPA encoder + predictor (Phase 1), then the proprio decoder h(s_t) (Phase 2)",
        description="Phase 1 trains a small CNN encoder (64 px input, D = 64) and an MLP predictor with the "
        "JEPA loss + SIGReg on frames --frameskip raw steps apart (LeWM: 5, the predictor sees the 5 "
        "raw actions concatenated, 10 inputs). Phase 2 freezes the encoder and fits h(proprio) ~ "
        "E(o_t). Episodes of the split's train part only are used for fitting (the split is the "
        "one the PushT experiments use: jlaw_gtsam.data.windows.split_episodes with --split-seed). "
        "Writes a checkpoint directory (config.json + safetensors) readable by "
        "jlaw_gtsam.models.checkpoint.load_checkpoint.",
    )
    q.add_argument("recording", metavar="RECORDING.h5", help="a recording made by `jlaw record pusht`")
    q.add_argument("-o", "--output", required=True, metavar="CKPT_DIR", help="checkpoint directory to write")
    q.add_argument("--steps", type=int, default=1500, help="Phase 1 optimisation steps (default 1500)")
    q.add_argument("--decoder-steps", type=int, default=1500, help="Phase 2 steps (default 1500)")
    q.add_argument("--batch-size", type=int, default=64, help="Phase 1 batch size (default 64)")
    q.add_argument("--frameskip", type=int, default=5, help="raw steps between frames (default 5, as LeWM)")
    q.add_argument("--image-size", type=int, default=64, help="encoder input size in pixels (default 64)")
    q.add_argument("--latent-dim", type=int, default=64, help="latent dimension D (default 64)")
    q.add_argument("--seed", type=int, default=0, help="seed of initialisation and batches (default 0)")
    q.add_argument("--split-seed", type=int, default=0, help="seed of the train/val/test episode split (default 0)")
    q.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    q.add_argument("--device", default="auto", help="auto (cuda when available), cpu or cuda (default auto)")
    q.add_argument("--force", action="store_true", help="replace CKPT_DIR if it is a checkpoint")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(handler=run_pusht)
    register_tum(envs)


def register_tum(envs) -> None:
    t = envs.add_parser(
        "tum",
        help="SE(3) sequences: JEPA encoder + odometry-conditioned predictor, pose decoder h(x), place model",
        description="Trains on TUM-layout sequence directories (rgb.txt, groundtruth.txt, and odometry.txt for the "
        "actions; depth.txt and intrinsics for calibrating loop verification; the layout 'jlaw scenes "
        "generate' writes). Phase 1: a CNN encoder and an MLP predictor with the JEPA loss + SIGReg, "
        "actions = measured odometry twists. Phase 2: h(x), an MLP from the camera pose to the frozen "
        "embedding; its held-out error (leave one sequence out) becomes the coupling sigma. Then a "
        "place-recognition model (logistic, on latent pairs) from the sequences' ground-truth revisits, "
        "which 'jlaw smooth' uses on latents and odometry only. Writes a checkpoint directory "
        "(config.json + weights.safetensors) whose meta holds the training metrics and sigmas.",
    )
    t.add_argument("sequences", nargs="+", metavar="SEQ_DIR", help="training sequence directories")
    t.add_argument("-o", "--output", required=True, metavar="CKPT_DIR", help="checkpoint directory to write")
    t.add_argument("--steps", type=int, default=1500, help="Phase 1 optimisation steps (default 1500)")
    t.add_argument("--decoder-steps", type=int, default=3000, help="Phase 2 steps per decoder fit (default 3000)")
    t.add_argument("--batch-size", type=int, default=32, help="Phase 1 batch size (default 32)")
    t.add_argument("--image-size", type=int, default=64, help="encoder input size in pixels (default 64)")
    t.add_argument("--latent-dim", type=int, default=32, help="latent dimension D (default 32)")
    t.add_argument("--min-gap", type=int, default=90, help="frames between a revisit's two views (default 90)")
    t.add_argument("--seed", type=int, default=0, help="seed of initialisation and batches (default 0)")
    t.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    t.add_argument("--device", default="auto", help="auto (cuda when available), cpu or cuda (default auto)")
    t.add_argument("--force", action="store_true", help="replace CKPT_DIR if it is a checkpoint")
    t.add_argument("--quiet", action="store_true", help="no progress bars and messages")
    t.set_defaults(handler=run_tum)


def run_tum(args) -> int:
    out = Path(args.output)
    if args.threads < 1:
        raise JlawError(f"--threads must be at least 1, got {args.threads}")
    if out.exists() and not args.force:
        raise JlawError(f"{out} exists; pass --force to replace it")
    if not out.resolve().parent.is_dir():
        raise JlawError(f"output directory {out.resolve().parent} does not exist")
    for d in args.sequences:
        p = Path(d)
        if not (p / "rgb.txt").is_file():
            raise JlawError(f"{p}: not a sequence directory (no rgb.txt)")
        if out.resolve() == p.resolve() or p.resolve() in out.resolve().parents:
            raise JlawError(f"{out}: the checkpoint must not be written into a training sequence")
    from jlaw_gtsam.commands.common import logger
    from jlaw_gtsam.pipelines.sequence_train import TumTrainConfig, train_tum

    cfg = TumTrainConfig(
        steps=args.steps,
        decoder_steps=args.decoder_steps,
        batch_size=args.batch_size,
        image_size=args.image_size,
        latent_dim=args.latent_dim,
        place_min_gap=args.min_gap,
        seed=args.seed,
        device=args.device,
    ).validate()
    meta = train_tum(args.sequences, out, cfg, progress=not args.quiet, say=logger(args.quiet), threads=args.threads)
    m, s, tr = meta["metrics"], meta["sigmas"], meta["train"]
    print(
        f"wrote {out}: phase 1 {tr['phase1_seconds']:.0f} s (pred RMS {m['pred_rms']:.4f} vs identity "
        f"{m['identity_rms']:.4f}), phase 2 {tr['phase2_seconds']:.0f} s (h(x) RMS {m['decoder_rms']:.4f}, "
        f"held out {m['heldout_decoder_rms']:.4f}), place threshold {meta['places']['loop']['threshold']:.2f}, "
        f"loop sigmas from {s['loop_x_source'].split(' (')[0]}"
    )
    return 0


def run_pusht(args) -> int:
    out = Path(args.output)
    for name in ("steps", "decoder_steps", "frameskip", "threads"):
        if getattr(args, name) < 1:
            raise JlawError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.batch_size < 2:
        raise JlawError(f"--batch-size must be at least 2, got {args.batch_size}")
    if not 16 <= args.image_size <= 512:
        raise JlawError(f"--image-size must be between 16 and 512, got {args.image_size}")
    if args.latent_dim < 1:
        raise JlawError(f"--latent-dim must be at least 1, got {args.latent_dim}")
    # every output check before any work (training takes minutes; save_checkpoint comes last)
    if not out.resolve().parent.is_dir():
        raise JlawError(f"output directory {out.resolve().parent} does not exist")
    recording = Path(args.recording)
    if out.exists() and recording.exists() and os.path.samefile(out, recording):
        raise JlawError(f"-o {out} is the input recording {recording}; give a checkpoint directory")
    if out.exists() and not args.force:
        raise JlawError(f"{out} exists; pass --force to replace it")
    from jlaw_gtsam.models.checkpoint import is_checkpoint_dir

    if out.exists() and not is_checkpoint_dir(out):
        raise JlawError(f"-o {out} exists and is not a jlaw checkpoint directory; not replacing it")
    from jlaw_gtsam.pipelines.pusht_train import train_pusht

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    def warn(msg):  # also with --quiet
        print(f"warning: {msg}", file=sys.stderr, flush=True)

    info = train_pusht(
        args.recording,
        out,
        steps=args.steps,
        decoder_steps=args.decoder_steps,
        batch_size=args.batch_size,
        frameskip=args.frameskip,
        image_size=args.image_size,
        latent_dim=args.latent_dim,
        seed=args.seed,
        split_seed=args.split_seed,
        threads=args.threads,
        device=args.device,
        progress=not args.quiet,
        say=say,
        warn=warn,
    )
    print(
        f"wrote {out}: phase 1 {info['phase1_seconds']:.0f} s (val pred MSE {info['val_pred_mse']:.4f} vs "
        f"identity {info['val_identity_mse']:.4f}), phase 2 {info['phase2_seconds']:.0f} s "
        f"(val MSE {info['decoder_val_mse']:.4f})"
    )
    return 0
