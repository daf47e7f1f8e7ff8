"""`jlaw train pusht|tum`: Phase 1 (JEPA encoder + predictor) and Phase 2 (decoder) on a PushT recording or on
TUM-layout SE(3) sequences (plus their place model)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from jlaw_gtsam.commands.smooth_sequences import CAMERA_HELP
from jlaw_gtsam.core.errors import JlawError

#: the options only the keypoint recipe has, with their defaults (`--encoder cnn` refuses any other value); the
#: defaults are `RecipeConfig()` / `KEYPOINT_ENCODER`'s, which made the shipped checkpoint (a test checks)
KEYPOINT_DEFAULTS = {
    "minutes": None,  # 10 unless --steps is given
    "val": [],
    "predictor_data": [],
    "plot": None,
    "stop_if_no_gain": False,
    "seg_len": 5,
    "mass_maps": 16,
    "mass_keep": 2,
    "mass_head": "fixed",
    "mass_clip": 3.0,
    "mass_merge": True,
    "rollout": 4,
    "sigreg": 0.02,
    "sigreg_mode": "both",
    "lr": 1e-3,
    "push_weight": 1.0,
    "eval_every": 300.0,
    "predictor_minutes": None,  # 4.95 x --minutes, none with --steps
    "predictor_steps": None,  # instead of --predictor-minutes
    "predictor_batch": 128,
    "predictor_lr": 1e-3,
    "predictor_rollout": None,  # --rollout (2 x --rollout x --frameskip raw steps with --predictor-substeps)
    "predictor_long_weight": 1.0,
    "predictor_starts": "first",
    "predictor_substeps": None,  # whenever phase 1b runs
    "substep_hidden": 256,
    "predictor_precision": "bf16",
    "encode_threads": None,  # --threads
}
K = KEYPOINT_DEFAULTS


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
        description="Default (--encoder keypoint): the world-model recipe of docs/pusht.md ('World model'), "
        "whose settings made the shipped checkpoint (its phase 1b ran on 20 more recordings, --predictor-data, and "
        "in a second process: docs/world_model.md). A keypoint encoder at 96 px (16 sharp + 16 soft soft-argmax "
        "heatmaps, split heads, D = 64) and a residual MLP predictor (3 x 512, no pull to identity) on frames "
        "--frameskip raw steps apart (the predictor sees the 5 raw actions concatenated, 10 inputs), trained on "
        "batches of --batch-size segments of --seg-len frames with the mean MSE of 1..--rollout-step open-loop "
        "rollouts + --sigreg x SIGReg (per latent part, pooled and per step), AdamW lr --lr (warm-up 100 steps, "
        "cosine to 5 %), for --minutes of CPU time (torch on --threads threads; or --steps); phase 1b then trains "
        "a fresh raw-step predictor alone for --predictor-minutes on the frozen encoder's latents of every "
        "training and --predictor-data frame (batches of --predictor-batch segments rolled out 2 x --rollout x "
        "--frameskip raw steps from their first frame), and the checkpoint composes it over the model step's "
        "raw actions. The encoder's "
        "latent also carries 16 colour mass maps (--mass-maps), whose moments give the block's angle. Every "
        "--eval-every CPU seconds the model is scored on the first --val recording (jlaw eval-model's "
        "metrics; not counted in the budget), at the end on all of them; without --val the split's val "
        "episodes of each training recording are held out. Phase 2 fits h(proprio) ~ E(o_t) on up to 20,000 "
        "training frames. --encoder cnn: the earlier recipe (a CNN at 64 px and an MLP predictor, one-step "
        "JEPA loss, --steps steps on the train episodes of one recording). Writes a checkpoint directory "
        "(config.json + safetensors) readable by jlaw_gtsam.models.load_world_model; its meta holds the "
        "arguments, steps, CPU and wall seconds, validation metrics and curves.",
    )
    q.add_argument("recordings", nargs="+", metavar="RECORDING.h5", help="recordings made by `jlaw record pusht`")
    q.add_argument("-o", "--output", required=True, metavar="CKPT_DIR", help="checkpoint directory to write")
    q.add_argument(
        "--encoder",
        choices=("keypoint", "cnn"),
        default="keypoint",
        help="keypoint: the world-model recipe (default); cnn: the earlier CNN recipe",
    )
    q.add_argument(
        "--minutes",
        type=float,
        help="keypoint: training budget in CPU minutes of this process (default 10 unless --steps is given)",
    )
    q.add_argument("--steps", type=int, help="optimisation steps (keypoint: instead of --minutes; cnn: default 1500)")
    q.add_argument(
        "--val",
        nargs="+",
        default=K["val"],
        metavar="VAL.h5",
        help="keypoint: held-out recordings scored during and after training (default: the split's val "
        "episodes of each training recording)",
    )
    q.add_argument(
        "--predictor-data",
        nargs="+",
        default=K["predictor_data"],
        metavar="REC.h5",
        help="keypoint: more recordings whose every episode trains phase 1b only: encoded one at a time by the "
        "frozen encoder after phase 1, so phase 1b can see several times the frames phase 1 holds in memory "
        "(docs/world_model.md, 'The data curve')",
    )
    q.add_argument(
        "--eval-every",
        type=float,
        default=K["eval_every"],
        help="keypoint: CPU seconds of training between validations (default 300)",
    )
    q.add_argument("--plot", metavar="CURVES.png", help="keypoint: draw the training and validation curves")
    q.add_argument(
        "--stop-if-no-gain",
        action="store_true",
        help="keypoint: stop at the first validation past a quarter of the budget where the predictor does not "
        "beat the identity (the checkpoint is still written; a warning is printed in any case)",
    )
    q.add_argument("--decoder-steps", type=int, default=1500, help="Phase 2 steps (default 1500)")
    q.add_argument(
        "--batch-size",
        type=int,
        help="keypoint: segments per batch (default 16); cnn: windows per batch (default 64)",
    )
    q.add_argument("--seg-len", type=int, default=K["seg_len"], help="keypoint: frames per segment (default 5)")
    q.add_argument(
        "--rollout", type=int, default=K["rollout"], help="keypoint: rollout horizon of the loss (default 4)"
    )
    q.add_argument("--sigreg", type=float, default=K["sigreg"], help="keypoint: SIGReg weight (default 0.02)")
    q.add_argument(
        "--sigreg-mode",
        choices=("both", "pooled", "per_step"),
        default=K["sigreg_mode"],
        help="keypoint: SIGReg over the pooled batch, per time step, or the mean of both (default)",
    )
    q.add_argument("--lr", type=float, default=K["lr"], help="keypoint: peak learning rate (default 1e-3)")
    q.add_argument(
        "--push-weight",
        type=float,
        default=K["push_weight"],
        help="keypoint: draw segments where the block moves this many times as often (default 1)",
    )
    q.add_argument("--frameskip", type=int, default=5, help="raw steps between frames (default 5, as LeWM)")
    q.add_argument("--image-size", type=int, help="encoder input size in pixels (default keypoint 96, cnn 64)")
    q.add_argument("--latent-dim", type=int, default=64, help="latent dimension D (default 64)")
    q.add_argument(
        "--mass-maps",
        type=int,
        default=K["mass_maps"],
        help="keypoint: also this many colour-class mass maps (centres fitted by k-means on training frames); the "
        "centroids and moments up to order 3 of the largest moving ones (--mass-keep) form a third latent part, so "
        "that the block's angle can be represented (default 16, as the shipped checkpoint; 0: none; "
        "docs/world_model.md)",
    )
    q.add_argument(
        "--mass-keep",
        type=int,
        default=K["mass_keep"],
        help="keypoint: at most this many of the mass maps, those of the largest moving objects on the training "
        "frames, enter the latent as a third part of 9 dimensions each (default 2; --latent-dim must exceed 9 x "
        "this by 2)",
    )
    q.add_argument(
        "--mass-head",
        choices=("linear", "fixed"),
        default=K["mass_head"],
        help="keypoint: the mass part of the latent through a learned square head that starts as the identity "
        "(linear) or the standardised moments as they are (fixed, default)",
    )
    q.add_argument(
        "--mass-merge",
        action=argparse.BooleanOptionalAction,
        default=K["mass_merge"],
        help="keypoint: a mass-map slot sums every colour class that moves with its object (the T's fill and "
        "outline shades; default) instead of keeping its largest class alone (--no-mass-merge)",
    )
    q.add_argument(
        "--mass-clip",
        type=float,
        default=K["mass_clip"],
        help="keypoint: bound the standardised mass-map features as c tanh(f / c) (default 3; 0: no bound)",
    )
    q.add_argument(
        "--predictor-minutes",
        type=float,
        help="keypoint: phase 1b, CPU minutes of training the predictor alone on the frozen encoder's latents of "
        "every training frame (encoding them first costs about 0.7 CPU-ms a frame; default 4.95 x --minutes, 49.5 of "
        "the default 10, and none with --steps; 0: none)",
    )
    q.add_argument(
        "--predictor-steps",
        type=int,
        default=K["predictor_steps"],
        help="keypoint: phase 1b for this many steps instead of --predictor-minutes (a budget that does not "
        "depend on the machine's load; the one to give with --device cuda)",
    )
    q.add_argument(
        "--predictor-batch",
        type=int,
        default=K["predictor_batch"],
        help="keypoint: segments per phase-1b batch (default 128)",
    )
    q.add_argument(
        "--predictor-lr", type=float, default=K["predictor_lr"], help="keypoint: phase-1b peak lr (default 1e-3)"
    )
    q.add_argument(
        "--predictor-rollout",
        type=int,
        default=K["predictor_rollout"],
        help="keypoint: phase 1b's loss rolls the predictor out 1..this many steps open-loop, on segments of this "
        "+ 1 frames (default: --rollout; with --predictor-substeps 2 x --rollout x --frameskip raw steps, twice phase "
        "1's time span; docs/world_model.md, 'Phase 1b')",
    )
    q.add_argument(
        "--predictor-long-weight",
        type=float,
        default=K["predictor_long_weight"],
        help="keypoint: the weight in phase 1b's loss of each horizon beyond --rollout, against 1 for the first "
        "--rollout (default 1: every horizon the same)",
    )
    q.add_argument(
        "--predictor-starts",
        choices=("all", "first"),
        default=K["predictor_starts"],
        help="keypoint: phase 1b rolls out from every frame of a segment (all) or from its first frame only "
        "(first, the default: fewer predictor calls a segment, more segments a step; docs/world_model.md, "
        "'Substeps')",
    )
    q.add_argument(
        "--predictor-substeps",
        action=argparse.BooleanOptionalAction,
        default=K["predictor_substeps"],
        help="keypoint: phase 1b fits a fresh raw-step predictor (its head at zero) on frames one raw step apart, "
        "--predictor-rollout counted in raw steps (default 2 x --rollout x --frameskip), and the checkpoint keeps it "
        "composed over a model step's raw actions instead of the phase-1 predictor (docs/world_model.md, "
        "'Substeps'; the default whenever phase 1b runs). --no-predictor-substeps: phase 1b refines the phase-1 "
        "predictor itself (the checkpoint shipped before)",
    )
    q.add_argument(
        "--substep-hidden",
        type=int,
        default=K["substep_hidden"],
        help="keypoint, with --predictor-substeps: the raw-step predictor's width (default 256)",
    )
    q.add_argument(
        "--predictor-precision",
        choices=("fp32", "bf16"),
        default=K["predictor_precision"],
        help="keypoint: phase 1b's arithmetic (default bf16, the shipped recipe's): bf16 runs its matrix products in "
        "bfloat16 under torch autocast (weights and optimiser stay float32), about half the CPU time a step where "
        "the CPU has AVX512-BF16 or AMX, so the same --predictor-minutes give about twice the steps; give fp32 on a "
        "CPU with neither (bfloat16 is emulated there, slower than float32)",
    )
    q.add_argument("--seed", type=int, default=0, help="seed of initialisation and batches (default 0)")
    q.add_argument("--split-seed", type=int, default=0, help="seed of the train/val/test episode split (default 0)")
    q.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    q.add_argument(
        "--encode-threads",
        type=int,
        default=K["encode_threads"],
        help="keypoint: torch threads of the passes that train nothing (the mass-map features, phase 1b's "
        "encoding of every frame, phase 2's targets); default --threads. More shorten them in wall time and give "
        "the same latents; training stays on --threads, since its budgets count CPU time summed over threads",
    )
    q.add_argument(
        "--device",
        default="auto",
        help="auto (cuda when torch sees one), cpu or cuda (default auto); keypoint: phases 1 and 1b train there "
        "and the checkpoint is written for the CPU; on a GPU give --steps and --predictor-steps, since CPU "
        "minutes there measure waiting",
    )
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
        "embedding; its error on the last sequence (held out of all training; with one sequence, its last "
        "quarter), inflated by that error's autocorrelation time, becomes the coupling sigma. Then a "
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
    t.add_argument(
        "--pose-weight",
        type=float,
        default=1.0,
        help="weight of the pose-aware encoder term, which makes the embedding a smooth function of the camera "
        "pose so that h(x) transfers to new paths of the room (0: plain JEPA + SIGReg; default 1). The last "
        "sequence (with one sequence, its last quarter) is held out of all training to measure h's error",
    )
    t.add_argument(
        "--no-augment",
        action="store_true",
        help="no colour / occlusion augmentation of the training clips (on by default: it keeps lighting and "
        "moving objects out of the embedding)",
    )
    t.add_argument("--seed", type=int, default=0, help="seed of initialisation and batches (default 0)")
    t.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    t.add_argument("--device", default="auto", help="auto (cuda when available), cpu or cuda (default auto)")
    t.add_argument("--camera", metavar="SPEC", help=CAMERA_HELP)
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
        if out.resolve() in p.resolve().parents:
            raise JlawError(f"-o {out} holds the training sequence {p}; give a new checkpoint directory")
    from jlaw_gtsam.models.checkpoint import is_checkpoint_dir

    if out.exists() and not is_checkpoint_dir(out):  # before training, not after it
        raise JlawError(f"-o {out} exists and is not a jlaw checkpoint directory; not replacing it")
    from jlaw_gtsam.core.io import check_writable_dir

    check_writable_dir(out.resolve().parent, f"-o {out}")  # read-only media, permissions: before training
    from jlaw_gtsam.commands.common import logger
    from jlaw_gtsam.pipelines.sequence_train import TumTrainConfig, train_tum

    cfg = TumTrainConfig(
        steps=args.steps,
        decoder_steps=args.decoder_steps,
        batch_size=args.batch_size,
        image_size=args.image_size,
        latent_dim=args.latent_dim,
        place_min_gap=args.min_gap,
        pose_weight=args.pose_weight,
        augment=not args.no_augment,
        seed=args.seed,
        device=args.device,
    ).validate()
    meta = train_tum(
        args.sequences,
        out,
        cfg,
        progress=not args.quiet,
        say=logger(args.quiet),
        threads=args.threads,
        camera=args.camera,
    )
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
    keypoint = args.encoder == "keypoint"
    for name in ("decoder_steps", "frameskip", "threads"):
        if getattr(args, name) < 1:
            raise JlawError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.steps is not None and args.steps < 1:
        raise JlawError(f"--steps must be at least 1, got {args.steps}")
    if args.encode_threads is not None and args.encode_threads < 1:
        raise JlawError(f"--encode-threads must be at least 1, got {args.encode_threads}")
    if args.batch_size is not None and args.batch_size < 2:
        raise JlawError(f"--batch-size must be at least 2, got {args.batch_size}")
    image_size = args.image_size if args.image_size is not None else (96 if keypoint else 64)
    if not 16 <= image_size <= 512:
        raise JlawError(f"--image-size must be between 16 and 512, got {image_size}")
    if args.latent_dim < (2 if keypoint else 1):
        raise JlawError(f"--latent-dim must be at least {2 if keypoint else 1}, got {args.latent_dim}")
    if args.mass_maps < 0:
        raise JlawError(f"--mass-maps must be at least 0, got {args.mass_maps}")
    if not (args.mass_clip >= 0 and args.mass_clip < float("inf")):
        raise JlawError(f"--mass-clip must be a finite number >= 0, got {args.mass_clip}")
    if args.mass_keep < 1:
        raise JlawError(f"--mass-keep must be at least 1, got {args.mass_keep}")
    if keypoint and args.mass_maps and args.latent_dim < 9 * min(args.mass_keep, args.mass_maps) + 2:
        raise JlawError(
            f"--latent-dim {args.latent_dim} is too small for {min(args.mass_keep, args.mass_maps)} mass maps "
            f"(9 dimensions each, plus 2): give at least {9 * min(args.mass_keep, args.mass_maps) + 2}, or "
            "--mass-maps 0"
        )
    if keypoint:
        cfg = _recipe_config(args)
    else:
        _refuse_keypoint_options(args)
    # every output check before any work (training takes minutes; save_checkpoint comes last)
    if not out.resolve().parent.is_dir():
        raise JlawError(f"output directory {out.resolve().parent} does not exist")
    inputs = [Path(r) for r in (*args.recordings, *args.val, *args.predictor_data)]
    for recording in inputs:
        if out.exists() and recording.exists() and os.path.samefile(out, recording):
            raise JlawError(f"-o {out} is the input recording {recording}; give a checkpoint directory")
        if not recording.is_file():
            raise JlawError(f"no recording {recording}")
    trained = [Path(r) for r in (*args.recordings, *args.predictor_data)]
    for i, a in enumerate(trained):  # a recording given twice would train on its frames twice
        for b in trained[i + 1 :]:
            if os.path.samefile(a, b):
                raise JlawError(f"{b} is given twice (the training and --predictor-data recordings must differ)")
    if out.exists() and not args.force:
        raise JlawError(f"{out} exists; pass --force to replace it")
    from jlaw_gtsam.models.checkpoint import is_checkpoint_dir

    if out.exists() and not is_checkpoint_dir(out):
        raise JlawError(f"-o {out} exists and is not a jlaw checkpoint directory; not replacing it")
    if args.plot:
        from jlaw_gtsam.commands.demo import check_output_file

        check_output_file(args.plot)

    def say(msg):
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    def warn(msg):  # also with --quiet
        print(f"warning: {msg}", file=sys.stderr, flush=True)

    if keypoint:
        from jlaw_gtsam.pipelines.pusht_train import train_pusht_world_model

        meta = train_pusht_world_model(
            args.recordings,
            out,
            val=args.val,
            predictor_data=args.predictor_data,
            config=cfg,
            encoder={
                "image_size": image_size,
                "latent_dim": args.latent_dim,
                "mass_maps": args.mass_maps,
                "mass_keep": args.mass_keep,
                "mass_head": args.mass_head,
                "mass_clip": args.mass_clip,
                "mass_merge": args.mass_merge,
            },
            decoder_steps=args.decoder_steps,
            split_seed=args.split_seed,
            threads=args.threads,
            encode_threads=args.encode_threads,
            plot=args.plot,
            progress=not args.quiet,
            say=say,
            warn=warn,
        )
        val = "; ".join(
            f"{name}: one-step / identity {v.get('one_step_ratio', float('nan')):.4f}"
            for name, v in meta["val"].items()
        )
        print(
            f"wrote {out}: phase 1 {meta['steps']} steps in {meta['train_cpu_seconds']:.0f} CPU-s "
            f"({meta['train_wall_seconds']:.0f} s wall){' (stopped early)' if meta['stopped_early'] else ''}, "
            + (
                f"phase 1b {meta['phase1b']['steps']} predictor steps in {meta['phase1b']['cpu_seconds']:.0f} "
                f"CPU-s (+{meta['phase1b']['encode_cpu_seconds']:.0f} to encode the frames), "
                if "phase1b" in meta
                else ""
            )
            + f"phase 2 {meta['phase2_seconds']:.0f} s"
            + (f"; validation {val}" if val else "")
        )
        return 0

    from jlaw_gtsam.pipelines.pusht_train import train_pusht

    info = train_pusht(
        args.recordings[0],
        out,
        steps=args.steps if args.steps is not None else 1500,
        decoder_steps=args.decoder_steps,
        batch_size=args.batch_size if args.batch_size is not None else 64,
        frameskip=args.frameskip,
        image_size=image_size,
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


def _recipe_config(args):
    from jlaw_gtsam.training.jepa import resolve_device
    from jlaw_gtsam.training.recipe import RecipeConfig

    if args.minutes is not None and args.steps is not None:
        raise JlawError("give --minutes or --steps, not both")
    minutes = args.minutes if args.minutes is not None else (None if args.steps is not None else RecipeConfig.minutes)
    for name in ("minutes", "eval_every"):
        v = getattr(args, name)
        if v is not None and not (v > 0 and v < float("inf")):
            raise JlawError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    if args.seg_len < 2 or args.rollout < 1 or args.rollout >= args.seg_len:
        raise JlawError(
            f"--rollout must be at least 1 and below --seg-len (got --rollout {args.rollout}, --seg-len {args.seg_len})"
        )
    if args.predictor_minutes is not None and args.predictor_steps is not None:
        raise JlawError("give --predictor-minutes or --predictor-steps, not both")
    if args.predictor_steps is not None and args.predictor_steps < 1:
        raise JlawError(f"--predictor-steps must be at least 1, got {args.predictor_steps}")
    if args.predictor_rollout is not None and args.predictor_rollout < 1:
        raise JlawError(f"--predictor-rollout must be at least 1, got {args.predictor_rollout}")
    if not (args.predictor_long_weight >= 0 and args.predictor_long_weight < float("inf")):
        raise JlawError(f"--predictor-long-weight must be a non-negative number, got {args.predictor_long_weight}")
    for name in ("sigreg", "lr", "push_weight"):
        v = getattr(args, name)
        if not (v >= 0 and v < float("inf")) or (name != "sigreg" and v == 0):
            raise JlawError(
                f"--{name.replace('_', '-')} must be a {'non-negative' if name == 'sigreg' else 'positive'} "
                f"number, got {v}"
            )
    return RecipeConfig(
        minutes=minutes,
        steps=args.steps if minutes is None else None,
        frameskip=args.frameskip,
        segments=args.batch_size if args.batch_size is not None else 16,
        seg_len=args.seg_len,
        rollout=args.rollout,
        push_weight=args.push_weight,
        sigreg=args.sigreg,
        sigreg_mode=args.sigreg_mode,
        lr=args.lr,
        eval_every=args.eval_every,
        stop_if_no_gain=args.stop_if_no_gain,
        seed=args.seed,
        predictor_minutes=args.predictor_minutes,
        predictor_segments=args.predictor_batch,
        predictor_lr=args.predictor_lr,
        predictor_rollout=args.predictor_rollout,
        predictor_long_weight=args.predictor_long_weight,
        predictor_starts=args.predictor_starts,
        predictor_substeps=args.predictor_substeps,
        substep_hidden=args.substep_hidden,
        predictor_precision=args.predictor_precision,
        predictor_steps=args.predictor_steps,
        device=str(resolve_device(args.device)),
    ).validate()


def _refuse_keypoint_options(args) -> None:
    """--encoder cnn: one recording, none of the keypoint recipe's options."""
    if len(args.recordings) > 1:
        raise JlawError("--encoder cnn trains on one recording (its train split); give one")
    given = [f"--{name.replace('_', '-')}" for name, default in K.items() if getattr(args, name) != default]
    if given:
        raise JlawError(f"{', '.join(given)}: only for --encoder keypoint")
