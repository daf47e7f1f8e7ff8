"""Phase 1b again on a checkpoint's frozen encoder: the predictor-side levers of docs/world_model.md, isolated.

    python experiments/world_model_refit_predictor.py --checkpoint jlaw_gtsam/assets/pusht_ckpt \
        --train train_a.h5 train_b.h5 train_s0.h5 train_s1.h5 --latents Z_train.npy \
        --minutes 15 --rollout 16 --long-weight 0.25 --fresh -o refit_ckpt
    jlaw eval-model test_goal.h5 test_jab.h5 val_spline.h5 val_train.h5 --checkpoint refit_ckpt --json out.json

A recipe run changes phase 1 and phase 1b together, so a phase-1b lever is confounded with the encoder it ran
on (and with phase 1's step count on a loaded machine). Here the encoder, the mass maps and h(proprio) are the
checkpoint's, byte for byte; only the predictor is trained again, by the recipe's own phase 1b
(`jlaw_gtsam.training.recipe.fit_predictor`) on the encoder's latents of every training frame, either from the
checkpoint's predictor (a fine-tune, the default) or from a fresh one of the same architecture (``--fresh``,
seeded by ``--seed``; ``--hidden`` / ``--depth`` size it, the checkpoint's by default; ``--zero-init`` starts
its residual head at zero). ``--latents`` caches
the latents (N, D) as .npy: the first run writes it, later runs on the same checkpoint and recordings (the row
count and the checkpoint's encoder digest are checked) read it, which saves the ~2 CPU minutes of encoding.
``--pushforward M`` adds, on segments of M + ``--rollout`` + 1 frames, the 1..``--rollout``-step loss from the
predictor's own m-step rollout (m drawn from 1..M each step, no gradient through those m steps);
``--input-noise S`` adds Gaussian noise to that loss's starting latents (alone, with M = 0, a denoising loss
beside the plain one). ``--substeps`` trains, instead of a frameskip-k predictor, a fresh raw-step predictor
(one raw action in, the next raw frame's latent out) on segments one raw step apart, ``--rollout`` counted in
raw steps, and ships it composed over the k raw actions of a model step (`SubstepPredictor`: the checkpoint's
predictor interface unchanged). ``--first-start`` rolls the loss out from each segment's first frame only
(``predictor_starts="first"``): ``--rollout`` predictor calls a segment instead of about ``--rollout``² / 2, so
a step of the same cost sees more segments. ``--then-rollout R --then-minutes M`` continues the trained
predictor (the raw step under ``--substeps``) for M more CPU minutes at horizon R (a short-then-long horizon
curriculum; ``--then-lr``). The output is a checkpoint directory that `jlaw eval-model` scores as it
scores the shipped one; its meta keeps the source's and adds ``refit`` (the flags, steps and CPU seconds).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.checkpoint import state_digest as encoder_digest
from jlaw_gtsam.models.encoder import encode
from jlaw_gtsam.models.predictor import build_predictor
from jlaw_gtsam.training.jepa import resolve_device
from jlaw_gtsam.training.recipe import PREDICTOR_PRECISIONS, RecipeConfig, Segments, action_stats, fit_predictor

STATE_DIMS = 6  # agent x, y, block x, y, cos, sin of the block angle


def source_step_config(predictor) -> dict:
    """The config of the predictor a fresh raw step copies its shape from: a substep predictor's raw step."""
    cfg = predictor.config()
    return cfg["step"] if cfg.get("kind") == "substep" else cfg


def state_features(state: np.ndarray) -> np.ndarray:
    return np.c_[state[:, :4], np.cos(state[:, 4]), np.sin(state[:, 4])]


def block_frame(points: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """(..., K, 2) points in the frame of the block whose (x, y, cos, sin) are ``s[..., 2:6]``."""
    c, sn = s[..., 4:5], s[..., 5:6]
    norm = torch.sqrt(c * c + sn * sn).clamp_min(1e-6)
    c, sn = (c / norm).unsqueeze(-1), (sn / norm).unsqueeze(-1)
    d = points - s[..., None, 2:4]
    return torch.cat([c * d[..., :1] + sn * d[..., 1:], -sn * d[..., :1] + c * d[..., 1:]], -1)


class LatentContactPredictor(torch.nn.Module):
    """``--contact``: the predictor given, beside (z, a), the agent and the action's targets in the block's frame,
    read from z by a fixed linear probe of the state (fitted on the training frames' recorded state): the
    geometry contact depends on, which an MLP on the latent must otherwise learn to compute. Started from the
    checkpoint's predictor with zero weights on the new inputs, it is that predictor at step 0."""

    history = 1

    def __init__(self, inner, W: np.ndarray, b: np.ndarray, n_raw: int):
        super().__init__()
        self.inner, self.n_raw = inner, int(n_raw)
        self.latent_dim, self.action_dim = inner.latent_dim, self.n_raw
        self.register_buffer("W", torch.as_tensor(np.asarray(W, np.float32)))
        self.register_buffer("b", torch.as_tensor(np.asarray(b, np.float32)))
        self.register_buffer("e_mean", torch.zeros(2 + self.n_raw))
        self.register_buffer("e_std", torch.ones(2 + self.n_raw))

    def extra(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        s = z @ self.W.to(z.dtype) + self.b.to(z.dtype)
        pts = torch.cat([s[..., None, 0:2], a.reshape(*a.shape[:-1], -1, 2)], -2)
        return block_frame(pts, s).flatten(-2)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        a = a.to(z.dtype)
        e = (self.extra(z, a) - self.e_mean.to(z.dtype)) / self.e_std.to(z.dtype)
        return self.inner(z, torch.cat([a, e], -1))


BLOCK_FRAME_SCALE = 50.0  # world units (the arena is 512 wide): the block-frame MLP's inputs and outputs ~ 1


class _MLP(torch.nn.Module):
    """``layers`` GELU layers of ``hidden``, then a linear map; inputs and outputs affinely scaled."""

    def __init__(self, n_in: int, n_out: int, hidden: int, layers: int):
        super().__init__()
        mods, width = [], n_in
        for _ in range(layers):
            mods += [torch.nn.Linear(width, hidden), torch.nn.GELU()]
            width = hidden
        self.net = torch.nn.Sequential(*mods, torch.nn.Linear(width, n_out))

    def forward(self, x):
        return self.net(x)


class LatentBlockFramePredictor(torch.nn.Module):
    """``--block-frame``: P(z, a) = P0(z, a) + g(s') - g(s). ``read`` (an MLP z -> s, the state's agent x, y,
    block x, y, cos, sin, fitted on the training frames' recorded state, then frozen) reads the state; an MLP of
    the agent and the action's targets in the block's frame predicts their displacement and the block's turn in
    that frame (equivariant: one contact function for every pose of the block); ``g`` (an MLP s -> z, fitted on
    the same frames) renders the moved state's change into the latent. Its last layer starts at zero, so at
    step 0 it is the source predictor P0."""

    history = 1

    def __init__(self, base, read, render, n_raw: int, hidden: int = 256, layers: int = 3):
        super().__init__()
        self.base, self.read, self.render = base, read, render
        self.latent_dim, self.action_dim = base.latent_dim, base.action_dim
        self.mlp = _MLP(2 * (1 + n_raw // 2), 5, hidden, layers)
        torch.nn.init.zeros_(self.mlp.net[-1].weight)
        torch.nn.init.zeros_(self.mlp.net[-1].bias)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        a = a.to(z.dtype)
        s = self.read(z)
        norm = torch.sqrt(s[..., 4:5] ** 2 + s[..., 5:6] ** 2).clamp_min(1e-6)
        c, si = s[..., 4:5] / norm, s[..., 5:6] / norm
        s = torch.cat([s[..., :4], c, si], -1)
        pts = torch.cat([s[..., None, 0:2], a.reshape(*a.shape[:-1], -1, 2)], -2)
        out = self.mlp(block_frame(pts, s).flatten(-2) / BLOCK_FRAME_SCALE) * BLOCK_FRAME_SCALE

        def to_world(d):
            return torch.cat([c * d[..., :1] - si * d[..., 1:], si * d[..., :1] + c * d[..., 1:]], -1)

        turn = out[..., 4:5] / BLOCK_FRAME_SCALE
        c2, s2 = c * torch.cos(turn) - si * torch.sin(turn), si * torch.cos(turn) + c * torch.sin(turn)
        moved = torch.cat([s[..., 0:2] + to_world(out[..., 0:2]), s[..., 2:4] + to_world(out[..., 2:4]), c2, s2], -1)
        return self.base(z, a) + self.render(moved) - self.render(s)


class _Scaled(torch.nn.Module):
    """y = mlp((x - in_mean) / in_std) * out_std + out_mean."""

    def __init__(self, mlp, in_mean, in_std, out_mean, out_std):
        super().__init__()
        self.mlp = mlp
        for name, v in (("im", in_mean), ("is_", in_std), ("om", out_mean), ("os", out_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(v, np.float32)))

    def forward(self, x):
        return self.mlp((x - self.im) / self.is_) * self.os + self.om


def _regress(module, X: torch.Tensor, Y: torch.Tensor, scale: torch.Tensor, minutes: float, seed: int) -> int:
    """Adam (lr 1e-3, batch 512) on mean ((module(X) - Y) / scale)^2 for ``minutes`` CPU minutes; the steps."""
    opt, rng, cpu, steps = torch.optim.Adam(module.parameters(), lr=1e-3), np.random.default_rng(seed), 0.0, 0
    while cpu < minutes * 60:
        t0 = time.process_time()
        i = torch.as_tensor(rng.integers(0, len(X), 512))
        loss = (((module(X[i]) - Y[i]) / scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
        cpu += time.process_time() - t0
    return steps


def block_frame_predictor(base, z: np.ndarray, state: np.ndarray, minutes: float = 2.0):
    """A `LatentBlockFramePredictor` around ``base``: the read-out z -> s and the render s -> z fitted first,
    ``minutes`` CPU minutes each, on every training frame (the render on the read-out's and on the true state,
    alternate batches, since it sees the read-out's at run time)."""
    f = state_features(state).astype(np.float32)
    Z, S = torch.as_tensor(np.asarray(z, np.float32)), torch.as_tensor(f)
    fm, fs = f.mean(0), f.std(0)
    torch.manual_seed(2)
    read = _Scaled(_MLP(z.shape[1], STATE_DIMS, 256, 2), np.zeros(z.shape[1]), np.ones(z.shape[1]), fm, fs)
    steps = _regress(read, Z, S, torch.as_tensor(fs), minutes, 0)
    for p in read.parameters():
        p.requires_grad_(False)
    with torch.no_grad():
        S_read = read(Z)
    rms = ((S_read - S) ** 2).mean(0).sqrt().numpy()
    print(f"block-frame read-out: {steps} steps, RMS on the training frames", np.round(rms, 3), flush=True)
    torch.manual_seed(1)
    render = _Scaled(_MLP(STATE_DIMS, z.shape[1], 256, 3), fm, fs, np.zeros(z.shape[1]), np.ones(z.shape[1]))
    both_X, both_Y = torch.stack([S_read, S], 1).reshape(-1, STATE_DIMS), Z.repeat_interleave(2, 0)
    steps = _regress(render, both_X, both_Y, torch.ones(()), minutes, 0)
    with torch.no_grad():
        r2 = [float(1 - ((render(x) - Z) ** 2).sum() / ((Z - Z.mean(0)) ** 2).sum()) for x in (S, S_read)]
    print(f"block-frame render: {steps} steps, R2 from the true state {r2[0]:.4f}, from the read-out {r2[1]:.4f}")
    return LatentBlockFramePredictor(base, read, render, base.action_dim)


def pushforward_losses(pred, emb: torch.Tensor, act: torch.Tensor, m: int, rollout: int, noise: float = 0.0):
    """``--pushforward`` / ``--input-noise``: the 1..``rollout``-step MSE from the predictor's own ``m``-step
    open-loop rollout of every frame of the (S, L, D) segments, those ``m`` steps without gradient (the
    "pushforward" trick: the predictor learns to step from where its own rollouts drift to, without
    backpropagating through them), the starting latents plus Gaussian noise of std ``noise``."""
    cur, out = emb[:, :-1], []
    if noise:
        cur = cur + noise * torch.randn_like(cur)
    for h in range(1, m + rollout + 1):
        if h > 1:
            cur = cur[:, :-1]
        if h <= m:
            with torch.no_grad():
                cur = pred(cur, act[:, h - 1 :])
        else:
            cur = pred(cur, act[:, h - 1 :])
            out.append(torch.nn.functional.mse_loss(cur, emb[:, h:]))
    return out


def contact_predictor(base, z: np.ndarray, state: np.ndarray, actions: np.ndarray, ep_len, k: int, fresh: bool):
    """A `LatentContactPredictor` around a copy of ``base`` widened by the extra inputs (zero weights on them
    unless ``fresh``), its probe fitted by ridge on every training frame."""
    f = state_features(state)
    X = np.c_[z.astype(np.float64), np.ones(len(z))]
    beta = np.linalg.solve(X.T @ X + 1e-3 * np.eye(X.shape[1]), X.T @ f)
    W, b = beta[:-1], beta[-1]
    rms = np.sqrt(((X @ beta - f) ** 2).mean(0))
    print("contact probe RMS on training frames (agent x, y, block x, y, cos, sin):", np.round(rms, 3), flush=True)
    cfg = {k_: v for k_, v in base.config().items() if k_ not in ("action_mean", "action_std")}
    n_raw, n_extra = base.action_dim, 2 + base.action_dim
    inner = build_predictor({**cfg, "action_dim": n_raw + n_extra})
    if not fresh:
        sd = base.state_dict()
        w_in = torch.zeros(inner.inp.weight.shape)
        w_in[:, : sd["inp.weight"].shape[1]] = sd["inp.weight"]  # [z, a] first, then the extra inputs
        sd["inp.weight"] = w_in
        inner.load_state_dict(sd)
    mean, std = base.action_norm.mean.double().numpy(), base.action_norm.std.double().numpy()
    inner.set_action_stats(np.r_[mean, np.zeros(n_extra)], np.r_[std, np.ones(n_extra)])
    pred = LatentContactPredictor(inner, W, b, n_raw)
    offs = np.r_[0, np.cumsum(ep_len)[:-1]]
    rows = np.concatenate([o + np.arange(n - k) for o, n in zip(offs, ep_len) if n > k])
    acts = np.concatenate([actions[rows + j] for j in range(k)], 1)
    with torch.no_grad():
        e = pred.extra(torch.as_tensor(z[rows]), torch.as_tensor(acts)).numpy()
    pred.e_mean.copy_(torch.as_tensor(e.mean(0)))
    pred.e_std.copy_(torch.as_tensor(e.std(0) + 1e-6))
    return pred


def load(paths):
    """(actions, episode lengths, states) of the recordings, concatenated; the pixels stay on disk."""
    actions, ep_len, state = [], [], []
    for p in paths:
        with Recording.open(p, require=("pixels", "action", "state")) as rec:
            actions.append(np.nan_to_num(rec.column("action").astype(np.float32)))
            state.append(rec.column("state").astype(np.float64))
            ep_len.append(np.asarray(rec.ep_len, dtype=np.int64))
    return np.concatenate(actions), np.concatenate(ep_len), np.concatenate(state)


def load_pixels(paths) -> np.ndarray:
    """Every frame of the recordings in one array, filled recording by recording (no second copy)."""
    sizes = []
    for p in paths:
        with Recording.open(p, require=("pixels",)) as rec:
            sizes.append(rec.num_steps)
            first = rec.rows(0, 1, ["pixels"])["pixels"]
    out = np.empty((sum(sizes), *first.shape[1:]), first.dtype)
    row = 0
    for p, n in zip(paths, sizes):
        with Recording.open(p, require=("pixels",)) as rec:
            out[row : row + n] = rec.column("pixels")
        row += n
    return out


def latents_for(
    encoder, paths, rows: int, cache: Path | None, digest: str, device: str = "cpu"
) -> tuple[np.ndarray, float]:
    """The encoder's latents of every frame of ``paths`` (``rows`` in all), from ``cache`` when it holds them;
    the pixels are read only when they must be encoded, one recording at a time (733,678 frames of 96 px are
    20 GB), on ``device``."""
    if cache is not None and cache.exists():
        z = np.load(cache)
        tag = json.loads(cache.with_suffix(".json").read_text())
        if z.shape[0] == rows and tag.get("encoder") == digest:
            return z, 0.0
        raise SystemExit(f"{cache}: cached for another encoder or recording set ({tag}, {z.shape[0]} rows); remove it")
    z, row, cpu = np.empty((rows, encoder.latent_dim), np.float32), 0, 0.0
    encoder.to(device)
    try:
        for p in paths:
            pixels = load_pixels([p])
            c0 = time.process_time()
            z[row : row + len(pixels)] = encode(encoder, pixels)
            cpu += time.process_time() - c0
            row += len(pixels)
    finally:
        encoder.to("cpu")
    if row != rows:
        raise SystemExit(f"the recordings hold {row} frames with pixels and {rows} with actions")
    if cache is not None:
        np.save(cache, z)
        cache.with_suffix(".json").write_text(json.dumps({"encoder": digest, "rows": len(z)}))
    return z, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="source checkpoint directory (its encoder stays frozen)")
    ap.add_argument("--train", nargs="+", required=True, metavar="REC.h5")
    ap.add_argument("--latents", type=Path, help="cache of the training latents (.npy; written when missing)")
    ap.add_argument("--minutes", type=float, help="phase 1b CPU minutes (default 15, unless --steps)")
    ap.add_argument("--steps", type=int, help="phase 1b steps instead of --minutes (the budget to give on a GPU)")
    ap.add_argument(
        "--device", default="cpu", help="cpu (default), cuda or auto: where the latents are encoded and phase 1b runs"
    )
    ap.add_argument("--batch", type=int, default=256, help="segments per step (default 256)")
    ap.add_argument("--lr", type=float, default=3e-4, help="peak lr (default 3e-4)")
    ap.add_argument("--rollout", type=int, default=4, help="phase 1b's horizon (default 4)")
    ap.add_argument("--long-weight", type=float, default=1.0, help="weight of horizons beyond 4 (default 1)")
    ap.add_argument("--fresh", action="store_true", help="a fresh predictor instead of the checkpoint's")
    ap.add_argument("--hidden", type=int, help="with --fresh: the predictor's width (default: the checkpoint's)")
    ap.add_argument("--depth", type=int, help="with --fresh: its residual blocks (default: the checkpoint's)")
    ap.add_argument(
        "--zero-init", action="store_true", help="with --fresh: its residual head starts at zero (P = identity)"
    )
    ap.add_argument(
        "--precision",
        choices=PREDICTOR_PRECISIONS,
        default="fp32",
        help="phase 1b's arithmetic (RecipeConfig.predictor_precision; default fp32): bf16 = matrix products in "
        "bfloat16 under torch autocast, about half the CPU time a step where the CPU has native bfloat16",
    )
    ap.add_argument("--seed", type=int, default=1, help="batches (and a fresh predictor's initialisation)")
    ap.add_argument("--wd", type=float, default=0.0, help="AdamW weight decay of the predictor (default 0)")
    ap.add_argument(
        "--dropout", type=float, default=0.0, help="with --substeps: residual dropout of the raw step (default 0)"
    )
    ap.add_argument(
        "--pushforward", type=int, default=0, metavar="M", help="add the loss from 1..M-step own rollouts (default 0)"
    )
    ap.add_argument("--input-noise", type=float, default=0.0, help="std of noise on that loss's start (default 0)")
    ap.add_argument("--block-frame", action="store_true", help="add a block-frame branch (LatentBlockFramePredictor)")
    ap.add_argument("--contact", action="store_true", help="block-frame contact inputs (LatentContactPredictor)")
    ap.add_argument(
        "--substeps", action="store_true", help="with --fresh: a raw-step predictor composed over a model step"
    )
    ap.add_argument(
        "--first-start", action="store_true", help="roll out from each segment's first frame only (not every frame)"
    )
    ap.add_argument(
        "--then-rollout", type=int, help="a second phase 1b, from where the first ended, at this longer horizon"
    )
    ap.add_argument("--then-minutes", type=float, default=0.0, help="that second phase's CPU minutes (default 0)")
    ap.add_argument("--then-lr", type=float, help="that second phase's peak lr (default --lr)")
    ap.add_argument("--eval", nargs="*", default=[], metavar="REC.h5", help="score on these (evaluate_world_model)")
    ap.add_argument("--json", type=Path, help="write the refit's record and the scores here")
    ap.add_argument("-o", "--output", help="checkpoint directory to write (not with --contact / --block-frame)")
    args = ap.parse_args(argv)
    if args.minutes is not None and args.steps is not None:
        ap.error("give --minutes or --steps, not both")
    if args.steps is not None and args.steps < 1:
        ap.error("--steps must be at least 1")
    if args.minutes is None and args.steps is None:
        args.minutes = 15.0
    if args.then_rollout is not None and args.steps is not None:
        ap.error("--then-rollout continues a CPU-minute budget: not with --steps")
    if args.pushforward < 0 or not args.input_noise >= 0:
        ap.error("--pushforward and --input-noise must be >= 0")
    if (args.hidden is not None or args.depth is not None or args.zero_init) and not args.fresh:
        ap.error("--hidden, --depth and --zero-init shape a fresh predictor: give --fresh")
    if args.substeps and not (args.fresh and args.zero_init):
        # the recipe's raw-step predictor (RecipeConfig.predictor_substeps) starts its head at zero: an ordinary
        # head, composed over 20 raw steps, started the loss at 27.5 and ended 2 of 8 cells (docs/world_model.md)
        ap.error("--substeps trains a fresh raw-step predictor with its head at zero: give --fresh --zero-init")
    if args.substeps and (args.contact or args.block_frame or args.pushforward or args.input_noise):
        ap.error("--substeps goes with the plain rollout loss only")
    if args.dropout and not args.substeps:
        ap.error("--dropout applies to the raw-step predictor: give --substeps")
    if (args.then_rollout is None) != (args.then_minutes <= 0):
        ap.error("--then-rollout and --then-minutes > 0 go together")
    if args.then_rollout is not None and (args.then_rollout < 1 or args.pushforward or args.input_noise):
        ap.error("--then-rollout must be >= 1, with the plain rollout loss only")
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the recipe does
    ck = load_checkpoint(args.checkpoint)
    k = ck.frameskip
    actions, ep_len, state = load(args.train)
    digest = encoder_digest(ck["encoder"])
    device = str(resolve_device(args.device))
    z, enc_cpu = latents_for(ck["encoder"], args.train, len(actions), args.latents, digest, device)
    print(f"{len(z)} latents ({enc_cpu:.0f} CPU-s to encode)", flush=True)
    rows = np.zeros((len(z), 1, 1, 3), np.uint8)
    seg_len = max(5, args.pushforward + args.rollout + 1) if args.pushforward else 5
    seg = Segments(rows, actions, ep_len, seg_len, k, state)  # phase_1b_segments: raw steps under --substeps
    if args.block_frame and (args.contact or args.fresh):
        ap.error("--block-frame widens the checkpoint's own predictor: not with --contact or --fresh")
    if args.block_frame:
        pred = block_frame_predictor(ck["predictor"], z, state)
    elif args.contact:
        torch.manual_seed(args.seed)
        pred = contact_predictor(ck["predictor"], z, state, actions, ep_len, k, args.fresh)
    elif args.substeps:  # fit_predictor builds the raw-step predictor (recipe.raw_step_predictor) from this one
        pred = ck["predictor"]
    elif args.fresh:
        torch.manual_seed(args.seed)
        cfg = {k_: v for k_, v in ck["predictor"].config().items() if k_ not in ("action_mean", "action_std")}
        cfg.update({k_: v for k_, v in (("hidden", args.hidden), ("depth", args.depth)) if v is not None})
        if args.zero_init:
            cfg["zero_init"] = True
        pred = build_predictor(cfg)
        pred.set_action_stats(*action_stats(actions, k))
    else:
        pred = ck["predictor"]
    cfg = RecipeConfig(
        seed=args.seed,
        wd_pred=args.wd,
        predictor_minutes=args.minutes,
        predictor_steps=args.steps,
        device=device,
        predictor_segments=args.batch,
        predictor_lr=args.lr,
        predictor_rollout=args.rollout,
        predictor_long_weight=args.long_weight,
        predictor_starts="first" if args.first_start else "all",
        frameskip=k,
        predictor_substeps=args.substeps,
        substep_hidden=args.hidden or source_step_config(ck["predictor"]).get("hidden", 256),
        substep_depth=args.depth,
        substep_dropout=args.dropout,
        predictor_precision=args.precision,
    )
    extra = None
    if args.pushforward or args.input_noise:

        def extra(p, emb, act, rng):  # the m draw follows the batch's, from the same generator
            m = int(rng.integers(1, args.pushforward + 1)) if args.pushforward else 0
            losses = pushforward_losses(p, emb, act, m, args.rollout, args.input_noise)
            return sum(losses) / len(losses)

    holder = SimpleNamespace(predictor=pred)
    info = fit_predictor(holder, seg, z, cfg, progress=False, say=print, extra_loss=extra)
    pred = holder.predictor  # under --substeps: the raw-step predictor composed over a model step
    then = None
    if args.then_rollout is not None:  # the same predictor (the raw step under --substeps), a longer horizon
        cfg2 = replace(
            cfg,
            predictor_minutes=args.then_minutes,
            predictor_rollout=args.then_rollout,
            predictor_lr=args.then_lr or args.lr,
            predictor_substeps=False,
        )
        seg2 = seg.with_length(seg.L, frameskip=1) if args.substeps else seg  # the raw-step cut phase 1b used
        inner = SimpleNamespace(predictor=pred.step if args.substeps else pred)
        then = fit_predictor(inner, seg2, z, cfg2, progress=False, say=print)
    comps = {**ck.components, "predictor": pred.eval()}
    refit = {
        "source": str(args.checkpoint),
        "encoder_digest": digest,
        "fresh": args.fresh,
        "train_recordings": [Path(p).name for p in args.train],
        **{
            k_: v
            for k_, v in vars(args).items()
            if k_
            in (
                "minutes",
                "steps",
                "batch",
                "lr",
                "rollout",
                "long_weight",
                "seed",
                "wd",
                "dropout",
                "hidden",
                "depth",
                "pushforward",
                "input_noise",
                "substeps",
                "zero_init",
                "first_start",
            )
        },
        **{k_: v for k_, v in info.items() if k_ not in ("curve", "substeps")},  # substeps: the flag above
        "encode_cpu_seconds": enc_cpu,
        "train_frames": int(len(z)),
        "curve": info["curve"],
    }
    refit["contact"], refit["block_frame"] = args.contact, args.block_frame
    if then is not None:
        refit["then"] = {"rollout": args.then_rollout, "minutes": args.then_minutes, "lr": args.then_lr or args.lr}
        refit["then"].update(then)
    if args.output and not (args.contact or args.block_frame):  # research wrappers: no checkpoint kind of their own
        save_checkpoint(args.output, comps, meta={**ck.meta, "refit": refit}, frameskip=k)
    print(json.dumps({k_: v for k_, v in refit.items() if k_ != "curve"}), flush=True)
    scores = {}
    if args.eval:
        from jlaw_gtsam.eval.world_model import evaluate_world_model
        from jlaw_gtsam.models.world_model import WorldModel

        model = WorldModel(ck["encoder"], pred, frameskip=k).eval()
        decoder = ck.components.get("decoder")
        for path in args.eval:
            with Recording.open(path, require=("pixels", "action", "state")) as r:
                res = evaluate_world_model(model, r, decoder=decoder, require_state=True)
            keys = ("one_step_ratio", "rollout_ratio_16", "probe_r2_block_xy", "block_after_16")
            scores[Path(path).name] = res
            print(Path(path).name, {k_: round(float(res[k_]), 4) for k_ in keys}, flush=True)
    if args.json:
        args.json.write_text(json.dumps({"refit": refit, "scores": scores}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
